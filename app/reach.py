"""Reach: tilting the tool where an arm cannot hold a warped pose as it was taught.

A trajectory carried onto a new rope can come down on the rope close to an arm's base or at the
edge of its reach; :func:`fit_reach` tips the tool there so that the arm can follow, checked by
the cell before anything moves.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from app.cell import Cell, CheckingCell, KinematicCell, Kinematics, LimitedCell, Sync, Waypoint

TILTS = np.deg2rad([10.0, 20.0, 30.0, 40.0])
"""Tool tilts tried at a pose the arm cannot reach as warped, radians (towards and away from
the arm's base)."""
TILT_RATE = np.deg2rad(1.0) / 0.01
"""How fast the tilt is brought in and taken out again along the path's horizontal length,
radians per metre (1 degree per cm: a 30 degree tilt over 30 cm)."""
JOINT_MARGIN = 0.1
"""A pose counts as comfortably reachable when IK solves it with every joint at least this far
from its limits, radians (a joint at its limit leaves no room for the path to it)."""


def tilted(rotation: np.ndarray, position: np.ndarray, base: np.ndarray, angle: float) -> np.ndarray:
    """``rotation`` (3, 3) turned by ``angle`` about the horizontal axis across the line from the
    arm's ``base`` (3,) to ``position`` (3,): positive tips the tool's tip back towards the base
    (the wrist moves outwards: reach near the base), negative away from it (far reach)."""
    d = np.asarray(position, float)[:2] - np.asarray(base, float)[:2]
    d /= max(float(np.linalg.norm(d)), 1e-9)
    axis = np.array([-d[1], d[0], 0.0])
    return Rotation.from_rotvec(axis * angle).as_matrix() @ rotation


def _needed_tilt(
    kin: Kinematics,
    position: np.ndarray,
    rotation: np.ndarray,
    base: np.ndarray,
    q0: np.ndarray | None,
    side: float = 1.0,
) -> tuple[float, np.ndarray | None]:
    """The smallest tilt (0 first, then ``TILTS`` either way, the sign of ``side`` first) at which
    the pose is comfortably reachable, and its joint angles; (0, None) when none is."""
    lower, upper = kin.lower + JOINT_MARGIN, kin.upper - JOINT_MARGIN
    first = 1.0 if side >= 0 else -1.0
    for angle in (0.0, *[s * a for a in TILTS for s in (first, -first)]):
        R = tilted(rotation, position, base, angle) if angle else rotation
        sol = kin.ik(position, R, q0=q0, restarts=2)
        if sol.success and np.all(sol.q >= lower) and np.all(sol.q <= upper):
            return angle, sol.q
    return 0.0, None


def fit_reach(cell: Cell, arm: str, waypoints: list[Waypoint]) -> tuple[list[Waypoint], float]:
    """The waypoints as the cell will run them: unchanged when the cell accepts them from where
    the arm is; otherwise with the tool tilted where the arm cannot hold it as warped.

    A trajectory carried onto a new rope can come down on the rope close to an arm's base (the
    elbow then folds against its limit, and the path to the pose needs joint speeds beyond the
    limits) or at the edge of its reach. A gripper grasping a rope needs its tip at the rope and
    its fingers across it, not to point straight down, so the tool is tipped about the horizontal
    axis across the line from the base: back towards the base near it, away from it far out.
    Each waypoint gets the smallest tilt in ``TILTS`` at which IK solves it with every joint
    ``JOINT_MARGIN`` from its limits; the tilts are then spread along the path's horizontal length
    at ``TILT_RATE`` (so they come and go smoothly, and a grasp's way down and up keep the
    grasp's tilt), and the cell checks the result; if it still refuses, every tilt grows by one
    step; then the whole trajectory is tilted alike, by each of ``TILTS`` either way, until the
    cell accepts one. Returns the waypoints and the largest tilt, radians (0: unchanged, also
    when nothing helps: the cell then refuses the trajectory as warped).

    Needs a cell that checks a trajectory beforehand (:class:`app.cell.CheckingCell`) and has
    kinematics (:class:`app.cell.KinematicCell`), as ``app.sim.SimCell``; any other cell gets the
    waypoints back unchanged.
    """
    if not (isinstance(cell, CheckingCell) and isinstance(cell, KinematicCell)) or not waypoints:
        return waypoints, 0.0
    check = cell.check
    bad, _ = check(arm, waypoints)
    if bad is None:
        return waypoints, 0.0
    kin = cell.kinematics(arm)
    base = np.asarray(kin.base, float)[:3, 3]
    need = np.zeros(len(waypoints))
    q: np.ndarray | None = np.asarray(cell.joints(arm).positions, float)
    side = 1.0
    for k, w in enumerate(waypoints):  # keep to one side along the path where either side works
        need[k], sol = _needed_tilt(kin, w.position, w.rotation, base, q, side)
        if sol is not None:
            q = sol
        if need[k]:
            side = float(np.sign(need[k]))
    xy = np.array([w.position[:2] for w in waypoints])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    gap = np.abs(s[:, None] - s[None, :])
    step = float(TILTS[1] - TILTS[0])
    profiles = []
    if np.any(need):
        for extra in (0.0, step):
            grown = np.where(need > 0, need + extra, np.where(need < 0, need - extra, 0.0))
            up = np.max(np.clip(grown, 0.0, None)[None, :] - TILT_RATE * gap, axis=1).clip(0.0, None)
            down = np.max(np.clip(-grown, 0.0, None)[None, :] - TILT_RATE * gap, axis=1).clip(0.0, None)
            profiles.append(np.where(up >= down, up, -down))  # the stronger side wins where both reach
    # then the whole trajectory tilted alike, the smaller tilts first
    profiles += [np.full(len(waypoints), sign * a) for a in TILTS for sign in (1.0, -1.0)]
    for angles in profiles:
        out = [
            Waypoint(arm, w.position, tilted(w.rotation, w.position, base, a) if a else w.rotation, w.gripper)
            for w, a in zip(waypoints, angles, strict=True)
        ]
        if check(arm, out)[0] is None:
            return out, float(np.max(np.abs(angles)))
    return waypoints, 0.0


MAX_LIFT = 0.01
"""The most a warped waypoint is raised to keep a gripper off the table, metres. A warp carries
heights over from the tracked rope, which is seen to a few millimetres in z, and the place points
of a step lie away from the rope, where the warp extrapolates: the fingertips of warped
``swing-tail`` steps (the ``loop`` task) were seen reaching 0.4-3.9 mm into the table. A breach
beyond this is not a matter of height noise and is refused."""
MAX_RELEASE_LIFT = 0.03
"""The most the waypoint where a gripper lets go of the rope (and the one before it, on the way
down) is raised, metres: the rope is let go a little higher and falls the rest of the way, where
``MAX_LIFT`` guards a grasp, which a raised gripper misses. A tool tilted to reach far across the
table (``fit_reach``) brings its fingertips lower than the tool's centre: a knock's recovery,
warped onto knot 78504's rope 13 cm farther across than it was taught, tilted 30 degrees and its
fingertips reached 18.9 mm into the table where it let go, and each repeat of that recovery was
refused (78504, 78507, 78510)."""


def fit_table(
    cell: Cell, trajectories: dict[str, list[Waypoint]], syncs: Sequence[Sync] = (), rounds: int = 8
) -> tuple[dict[str, list[Waypoint]], dict[str, float]]:
    """The trajectories with each waypoint the cell finds a gripper too near the table on the
    way to (``app.cell.LimitedCell``) raised by that breach plus 1 mm, with the one before it, until
    the motion keeps off the table, at most ``MAX_LIFT`` in all for any waypoint
    (``MAX_RELEASE_LIFT`` for a waypoint where the gripper lets go, and the one before it) and
    ``rounds`` tries. Returns the trajectories and the largest lift per arm (metres; 0:
    unchanged). A cell that cannot check, or a motion refused for anything else, is left as it
    is (``check_motion`` then says why when the loop checks it)."""
    if not isinstance(cell, LimitedCell):
        return trajectories, {}
    out = {arm: list(wps) for arm, wps in trajectories.items()}
    lifted = {arm: np.zeros(len(wps)) for arm, wps in out.items()}
    for _ in range(rounds):
        refusal = cell.check_motion(out, syncs)
        if refusal is None or refusal.limit != "table" or refusal.arm not in out or refusal.waypoint is None:
            break
        arm, k = refusal.arm, refusal.waypoint
        up = refusal.by + 0.001
        wps = out[arm]
        ks = [j for j in (k - 1, k) if 0 <= j < len(wps)]
        lets_go = 0 < k < len(wps) and (wps[k - 1].gripper, wps[k].gripper) == ("closed", "open")
        if any(lifted[arm][j] + up > (MAX_RELEASE_LIFT if lets_go else MAX_LIFT) for j in ks):
            break
        for j in ks:
            w = out[arm][j]
            out[arm][j] = Waypoint(arm, w.position + [0.0, 0.0, up], w.rotation, w.gripper)
            lifted[arm][j] += up
    return out, {arm: float(v.max(initial=0.0)) for arm, v in lifted.items()}


HALF_TURN = Rotation.from_euler("z", np.pi).as_matrix()
"""A tool turned half a turn about the vertical grasps as before (two fingers, closing alike)."""


def by_the_other_arm(
    cell: Cell, trajectories: dict[str, list[Waypoint]]
) -> tuple[dict[str, list[Waypoint]], dict[str, float], dict[str, float]] | None:
    """A one-arm motion (``trajectories``: {arm: waypoints} as warped, before ``fit_reach``) made
    by the other arm instead, when the cell refuses it by the arm it was taught with: the same
    path, each tool rotation turned half a turn about the vertical so that the tool points the
    way the other arm points it, fitted to that arm's reach (``fit_reach``) and kept off the
    table (``fit_table``). A move warped far across the table, onto the other arm's side, is
    made by that arm as an operator would, rather than by a tool tilted until its fingertips
    reach into the table. Returns (trajectories, tilts, lifts) as ``app.loop.Repeater.plan``
    keeps them, or None: not one arm moving, the other arm holding the rope, a cell that cannot
    check, or the other arm refused too."""
    if len(trajectories) != 1 or not isinstance(cell, LimitedCell):
        return None
    ((arm, wps),) = trajectories.items()
    others = [a for a in cell.arms if a != arm]
    if len(others) != 1 or cell.holding(others[0]):
        return None
    other = others[0]
    moved = [Waypoint(other, w.position, HALF_TURN @ w.rotation, w.gripper) for w in wps]
    fitted, tilt = fit_reach(cell, other, moved)
    out, lifts = fit_table(cell, {other: fitted})
    if cell.check_motion(out) is not None:
        return None
    return out, {other: tilt}, lifts
