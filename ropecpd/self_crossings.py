"""A tracked rope's crossings with itself: which strand is on top, kept from frame to frame.

Strands pass over one another, never through. Seen along a view direction (towards the camera,
or straight down onto a z-up table when no camera is known), two segments of the chain that are
not neighbours cross where their projections intersect (:func:`ropecpd.topology.crossings` in a
frame whose z is the view direction); the strand nearer the camera is on top, and the strand
under it is hidden there. A registration cannot tell the two strands' heights apart where the
lower one is hidden: its nodes take the upper strand's points or follow the kernel, and may end
above it, or level with it. So, after each frame's fit:

* every crossing of the new chain is matched to one of the crossings held from the frames
  before (the same pair of strands: both places along the rope within ``MATCH_NODES`` nodes of
  the held ones) and keeps the order it had; a crossing that is new takes the order the fit
  shows beside it (:func:`_beside`: the strands two nodes either side of the crossing, outside
  each other's width and seen, the upper one bent up over the lower), and is not held while
  the strands lie level there (within half a radius);
* where the frame's cloud is given and shows both strands beside a crossing, it says which is on
  top (:func:`cloud_on_top`: the seen surface of the upper strand lies higher there), rather
  than the chain's heights, which the held order set: a crossing held for ``KEEP_AGE`` frames
  turns over after ``FLIP_FRAMES`` frames in a row of the cloud showing the other strand on top
  (an arm drags a strand under another as often as over it), frames in which the chain lay still
  there (within a radius of the frame before): a chain still catching up with the rope after an
  arm has left it crosses where the rope no longer does, beside other strands the rope has laid
  over or under it, which the cloud shows (seed 48001: the loop's closing crossing turned the
  wrong way round in the three frames after the arm left, beside the loop's far side rising over
  the tail, which the chain had not yet reached); a new crossing, or one held fewer
  frames, takes the cloud's order at once. Its order came from the chain's heights alone, and
  where strands come out from under an arm those are no evidence: the hidden strand's nodes,
  catching up with the rope, land on the upper strand's points and lie on top (in knot repeats
  the loop's far side laid over the tail under the arm was held the other way round, seeds
  48000 and 48002). Where another crossing lies within ``CROWD`` radii, whose strands the
  cloud beside this one shows, the cloud is read at the crossing itself instead
  (:func:`surface_on_top`: the top layer of the seen surface there runs along the upper
  strand). A crossing the chain holds none of (its strands level) is not
  made from the cloud: a chain wavering across a rope that lies beside itself makes crossings
  for a frame or two, and read from the cloud they were held where the chain's level strands
  hold none (bench/track_real.py, DLO2 at 30 Hz: 0.44 -> 0.47 cm, two frames over 5 cm);
* where the strand on top is less than two radii above the lower one (the tubes would
  intersect), the two are pushed apart along the view direction until they are not, the push
  shared in proportion to 1 / (1 + posterior mass) of each (the hidden strand, which saw no
  points, moves; the seen one stays) and draped along the rope over ``drape`` nodes either side
  (the rope bends over the other strand, it does not kink).

This is CDCPD2's constraint that no segment passes through another, with the order of every
crossing kept, which neither it nor TrackDLO nor mBEST says.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import scipy.spatial.distance

from .topology import crossings as _plan_crossings

__all__ = ["HeldCrossing", "cloud_on_top", "keep_over_under", "view_frame"]

MATCH_NODES = 3.0
"""A crossing of the new chain is the held one when both of its places along the rope lie within
this many nodes of the held one's (a crossing moves along the rope by less than a node a frame at
the speeds tracked, 3 cm a frame on 2 cm spacing)."""
KEEP_UNSEEN = 50
"""Frames a held crossing is remembered while the chain does not cross there (5 s of the cell's
repeat loop, under 2 s at a camera's 30 Hz): an arm passing over a crossing hides it, and a
crossing made again at the same places within that time is the same one, in the same order."""
FLIP_FRAMES = 3
"""Frames in a row in which the cloud must show the other strand on top before a held crossing
turns over (:func:`cloud_on_top`): a strand the arm drags can slide under the other one, which
no held order foresees; one frame's evidence, with the chain a little off the rope, is not
enough. Only frames in which no gripper holds the rope count: pulled round a loop, a rope can
show its lower strand higher beside the crossing (knot seed 70019: 3-7 mm for the frames of
``tail-round``'s carry, the gripper 12-15 cm off, the simulator's rope the right way round
throughout; ``over-tail`` was then refused for it), and a strand dragged under still shows so
once the rope lies still."""
HOLD_REACH = 6
"""Nodes along the rope either side of a node a gripper holds within which :func:`cloud_on_top`
is not asked: the gripper lifts the rope there, and a strand lifted beside a crossing lies higher
than the strand it passes under."""
BAND_POINTS = 10
"""Points the cloud must have along each strand beside a crossing for :func:`cloud_on_top` to
judge it: fewer, and the chain does not lie on the rope there (or an arm hides it)."""
CROWD = 8.0
"""Crossings closer than this many rope radii in plan are not read from the cloud beside them
(:func:`cloud_on_top`): each one's window of four radii then takes in the strands of the other,
bent up over it or down under it, beside the crossing asked about. In a knot's core (the tail
under the loop's first side, the loop's far side over the tail 3-4 cm on) the cloud beside them
was right on 52 % of such crossing-frames in development repeats, against 94 % for crossings
alone, and turned a crossing the tracker held rightly the other way round after the arm let go.
They are read at themselves instead (:func:`surface_on_top`): on the final frames of 100 knot
repeats, 147 of 171 crossings right, against 137 for the order the tracker held."""
KEEP_AGE = 3
"""Frames a crossing must have been held before it is remembered unseen, or matched from twice
``MATCH_NODES`` away: a chain that wavers across itself for a frame or two makes crossings that
are none (remembered, they pushed strands of a rope lying beside itself apart later)."""


@dataclass(frozen=True)
class HeldCrossing:
    """A crossing the tracker holds: fractional node indices ``a`` of the strand on top and ``b``
    of the strand under it."""

    a: float
    b: float
    unseen: int = 0  # frames in a row in which the chain did not cross there
    age: int = 1  # frames in which the chain crossed there
    against: int = 0  # frames in a row in which the cloud showed the other strand on top


def view_frame(X: np.ndarray, camera: np.ndarray | None) -> np.ndarray:
    """(3, 3) rotation R whose third row is the unit view direction (from the chain X (N, 3)
    towards the camera; +z, straight down onto a z-up table, without one): X @ R.T has the
    height towards the camera as its z."""
    if camera is None:
        return np.eye(3)
    u = np.asarray(camera, float) - X.sum(axis=0) / len(X)
    u /= max(math.sqrt(float(u @ u)), 1e-12)
    e1 = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 -= float(e1 @ u) * u
    e1 /= math.sqrt(float(e1 @ e1))
    e2 = [u[1] * e1[2] - u[2] * e1[1], u[2] * e1[0] - u[0] * e1[2], u[0] * e1[1] - u[1] * e1[0]]
    return np.array([e1, e2, u])


def _at(h: np.ndarray, f: float) -> float:
    """h (N,) at fractional node index f."""
    i = min(int(f), len(h) - 2)
    return float(h[i] + (f - i) * (h[i + 1] - h[i]))


def _beside(h: np.ndarray, f: float, reach: int = 2) -> float:
    """Mean of h (N,) at the nodes ``reach`` either side of fractional index f (those on the chain):
    where a strand lies beside a crossing, outside the other strand's width, and is seen."""
    c = int(round(f))
    idx = [i for i in (c - reach, c + reach) if 0 <= i < len(h)]
    return float(np.mean(h[idx]))


@functools.lru_cache(maxsize=8)
def _apart(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the n segments of a chain, in scipy's condensed pair order (pdist): the positions of
    the pairs two or more apart along the chain (neighbours share a node and never cross), and
    the two segments of each of those pairs."""
    i, j = np.triu_indices(n, k=1)
    k = np.flatnonzero(j - i >= 2)
    return k, i[k], j[k]


def _match(
    held: list[HeldCrossing], fa: float, fb: float, reach: float, taken: set[int]
) -> HeldCrossing | None:
    """The held crossing whose places along the rope lie within ``reach`` nodes of fa and fb (in
    either order), the nearest of them, leaving out those in ``taken`` (ids); None if none. A
    crossing is looked for twice: within ``MATCH_NODES``, then, among the held crossings no other
    crossing of the frame took, within twice that (a strand dragged through a crossing moves
    along it by more than a node a frame)."""
    best, far = None, math.inf
    for c in held:
        if id(c) in taken:
            continue
        d = min(max(abs(c.a - fa), abs(c.b - fb)), max(abs(c.a - fb), abs(c.b - fa)))
        if d <= reach and d < far:
            best, far = c, d
    return best


def _found(V: np.ndarray) -> list[tuple[float, float]]:
    """(fa, fb) per plan crossing of V (N, 3) in the view frame: fractional node indices fa < fb
    of the two strands there. Two segments cross in plan only where their midpoints lie within
    the sum of their half lengths, so a chain with no such pair of segments (most frames) has
    none; that is checked first, in one pass over the pairs."""
    P = V[:, :2]
    seg = np.diff(P, axis=0)
    half = 0.5 * np.sqrt(np.einsum("sd,sd->s", seg, seg))
    k, i, j = _apart(len(seg))
    d2 = scipy.spatial.distance.pdist(P[:-1] + 0.5 * seg, "sqeuclidean")[k]
    if not (d2 <= (half[i] + half[j]) ** 2).any():
        return []
    return [(c.i + c.s, c.j + c.t) for c in _plan_crossings(V)]


def _direction(P: np.ndarray, f: float, span: int = 2) -> np.ndarray:
    """Unit plan direction of the chain P (N, 2) at fractional index f, over ``span`` nodes either side."""
    i = int(round(f))
    d = P[min(i + span, len(P) - 1)] - P[max(i - span, 0)]
    return d / max(math.hypot(float(d[0]), float(d[1])), 1e-12)


def _midpoint(P: np.ndarray, fa: float, fb: float) -> np.ndarray:
    """(2,) the plan point of the crossing of the chain P (N, 2) at fractional indices fa and fb:
    midway between the two strands' places there."""
    return 0.5 * np.array([_at(P[:, 0], fa) + _at(P[:, 0], fb), _at(P[:, 1], fa) + _at(P[:, 1], fb)])


def _crowded(V: np.ndarray, found: list[tuple[float, float]], near: float) -> list[bool]:
    """Per crossing of ``found`` (fractional node indices on the chain V (N, 3)): whether another
    one lies within ``near`` of it in plan."""
    if len(found) < 2:
        return [False] * len(found)
    pts = np.array([_midpoint(V[:, :2], fa, fb) for fa, fb in found])
    D = scipy.spatial.distance.squareform(scipy.spatial.distance.pdist(pts))
    np.fill_diagonal(D, np.inf)
    return [bool(d < near) for d in D.min(axis=1)]


def cloud_on_top(
    cloud: np.ndarray, V: np.ndarray, fa: float, fb: float, radius: float, whole: bool = False
) -> float | None:
    """Which strand the cloud shows on top at the crossing of the chain V (N, 3) at fractional
    indices fa and fb, both in the view frame (z towards the camera): how much higher, metres,
    the seen surface of strand a is than that of strand b beside the crossing (positive: a on
    top), or None where the cloud does not show both.

    Where two strands cross, the lower one is hidden under the upper one's width only; beside
    that, both are seen, and the upper one, bent over the lower, lies about a diameter higher
    there, while the lower one lies on the table. So: the points within four radii of the
    crossing that lie along one strand (within 0.7 radius of its axis in plan) and off the other
    (over 1.2 radii from its axis), for each strand; the difference of their median heights.
    This reads the order from the camera's points alone, not from the chain's own heights,
    which the held order itself set."""
    P = V[:, :2]
    p = _midpoint(P, fa, fb)
    da, db = _direction(P, fa), _direction(P, fb)
    Q = cloud[:, :2] - p
    near = np.einsum("nd,nd->n", Q, Q) < (4.0 * radius) ** 2
    Q, z = Q[near], cloud[near, 2]
    off_a = np.abs(Q[:, 0] * da[1] - Q[:, 1] * da[0])
    off_b = np.abs(Q[:, 0] * db[1] - Q[:, 1] * db[0])
    on_a = (off_a < 0.7 * radius) & (off_b > 1.2 * radius)
    on_b = (off_b < 0.7 * radius) & (off_a > 1.2 * radius)
    if np.count_nonzero(on_a) < BAND_POINTS or np.count_nonzero(on_b) < BAND_POINTS:
        return None
    if whole:  # each strand seen on both sides of the other
        along_a = Q[:, 0] * da[0] + Q[:, 1] * da[1]
        along_b = Q[:, 0] * db[0] + Q[:, 1] * db[1]
        half = BAND_POINTS // 2
        for band, along in ((on_a, along_a), (on_b, along_b)):
            if np.count_nonzero(band & (along > 0)) < half or np.count_nonzero(band & (along < 0)) < half:
                return None
    return float(np.median(z[on_a]) - np.median(z[on_b]))


SURFACE_REACH = 1.5
"""Radii from a crossing's plan point within which :func:`surface_on_top` takes the seen surface."""
SURFACE_LAYER = 0.75
"""Radii below the highest of those points that the top layer reaches."""
SURFACE_POINTS = 8
"""Points the top layer must have for :func:`surface_on_top` to judge."""


def surface_on_top(cloud: np.ndarray, V: np.ndarray, fa: float, fb: float, radius: float) -> float | None:
    """Which strand the cloud shows on top at the crossing itself, for crossings too crowded for
    :func:`cloud_on_top`: the seen surface within ``SURFACE_REACH`` radii of the crossing's plan
    point, its top ``SURFACE_LAYER`` radii, is the upper strand's, and runs along it. Returns
    |u . d_a| - |u . d_b| for u the principal plan direction of those points and d the two
    strands' directions (positive: a on top), or None where fewer than ``SURFACE_POINTS`` are
    seen. cloud and V in the view frame (z towards the camera)."""
    P = V[:, :2]
    p = _midpoint(P, fa, fb)
    Q = cloud[:, :2] - p
    near = np.einsum("nd,nd->n", Q, Q) < (SURFACE_REACH * radius) ** 2
    if np.count_nonzero(near) < SURFACE_POINTS:
        return None
    z = cloud[near, 2]
    top = Q[near][z > z.max() - SURFACE_LAYER * radius]
    if len(top) < SURFACE_POINTS:
        return None
    top = top - top.mean(axis=0)
    _, vecs = np.linalg.eigh(top.T @ top)
    u = vecs[:, -1]
    return float(abs(u @ _direction(P, fa)) - abs(u @ _direction(P, fb)))


def keep_over_under(
    X: np.ndarray,
    held: list[HeldCrossing],
    radius: float,
    camera: np.ndarray | None = None,
    mass: np.ndarray | None = None,
    drape: float = 2.0,
    rounds: int = 3,
    cloud: np.ndarray | None = None,
    held_nodes: Iterable[int] = (),
    previous: np.ndarray | None = None,
) -> tuple[np.ndarray, list[HeldCrossing]]:
    """The chain X (N, 3), metres, with every crossing in its held order and the strand on top at
    least 2 ``radius`` above the lower one (module docstring), and the crossings to hold from now
    on. held: the crossings held until now;
    camera: (3,) where the camera is, None for straight above; mass: (N,) posterior mass P1 per
    node (None: equal); drape: how many nodes either side of a crossing share its push.
    cloud: (M, 3) the frame's points, metres (None: the chain's heights alone). With it, the
    cloud says which strand is on top where it shows both beside a crossing
    (:func:`cloud_on_top`, by at least half ``radius``): a crossing held ``KEEP_AGE`` frames turns
    over once the cloud has shown the other strand on top ``FLIP_FRAMES`` frames in a row with
    nothing in ``held_nodes``
    (a strand dragged under the other, which the held order would keep above it), a younger
    one (its order read from the chain's heights) takes the cloud's at once; not within
    ``HOLD_REACH`` nodes along the rope of ``held_nodes`` (nodes a gripper holds, lifting the rope
    beside them), nor where another crossing lies within ``CROWD`` radii (the cloud beside one
    shows the other's strands bent over or under it). previous: (N, 3) the chain of the frame
    before (None: taken as still); a held crossing's strands that moved a ``radius`` or more
    since are not turned over by the cloud in that frame (module docstring)."""
    R = view_frame(X, camera)
    V = X @ R.T
    C = None if cloud is None or len(cloud) == 0 else np.asarray(cloud, float) @ R.T
    lifted = np.array(sorted(held_nodes), dtype=float)
    moved = None if previous is None else np.linalg.norm(np.asarray(X, float) - previous, axis=1)

    def resting(f: float) -> bool:
        """Whether the chain lay still this frame at fractional index f (within a radius, over
        the nodes beside it): a chain still catching up with the rope (an arm has just left it)
        crosses where the rope does not, and the cloud beside such a crossing shows other
        strands."""
        if moved is None:
            return True
        c = int(round(f))
        return float(moved[max(c - 1, 0) : c + 2].max()) < radius

    read: dict[tuple[float, float, bool, bool], float | None] = {}

    def judged(f: float) -> bool:
        return not lifted.size or float(np.abs(lifted - f).min()) > HOLD_REACH

    def seen_on_top(fa: float, fb: float, whole: bool = False, crowd: bool = False) -> float | None:
        """cloud_on_top where the cloud is asked, once a crossing: the rounds push heights only,
        so a crossing's places in plan, and what the cloud shows there, stay as they are. A
        crowded crossing is read at itself (``surface_on_top``), in units of a radius where its
        direction test is sure (by half), else None."""
        if C is None or not (judged(fa) and judged(fb)):
            return None
        if (fa, fb, whole, crowd) not in read:
            if crowd:
                t = surface_on_top(C, V, fa, fb, radius)
                read[fa, fb, whole, crowd] = None if t is None or abs(t) < 0.5 else math.copysign(radius, t)
            else:
                read[fa, fb, whole, crowd] = cloud_on_top(C, V, fa, fb, radius, whole)
        return read[fa, fb, whole, crowd]

    N = len(X)
    w = 1.0 / (1.0 + (np.zeros(N) if mass is None else np.asarray(mass, float)))
    k = np.arange(N, dtype=float)
    new_held: list[HeldCrossing] = []
    used: set[int] = set()
    established = [c for c in held if c.age >= KEEP_AGE]
    for _ in range(rounds):
        pushed = False
        found = _found(V)
        new_held = []
        used = set()
        crowded = _crowded(V, found, CROWD * radius) if C is not None else [False] * len(found)
        for (fa, fb), crowd in zip(found, crowded, strict=True):
            match = _match(held, fa, fb, MATCH_NODES, set()) or _match(
                established, fa, fb, 2 * MATCH_NODES, used
            )
            against = 0
            if match is not None:
                used.add(id(match))
                a_on_top = abs(match.a - fa) + abs(match.b - fb) <= abs(match.a - fb) + abs(match.b - fa)
                against = match.against
                seen = seen_on_top(fa, fb, crowd=crowd)
                if seen is not None and abs(seen) >= 0.5 * radius:  # else level: no order to read
                    if match.age < KEEP_AGE and (crowd or seen_on_top(fa, fb, whole=True) is not None):
                        a_on_top, against = seen > 0.0, 0  # its order was the chain's: the cloud's now
                    elif resting(fa) and resting(fb) and not lifted.size:  # not while pulled
                        against = against + 1 if (seen > 0.0) != a_on_top else 0
                if against >= FLIP_FRAMES:
                    a_on_top, against = not a_on_top, 0
            else:
                side = _beside(V[:, 2], fa) - _beside(V[:, 2], fb)
                if abs(side) < 0.5 * radius:  # the strands lie level beside it: nothing to hold yet
                    continue
                a_on_top = side > 0.0
                seen = seen_on_top(fa, fb, whole=True, crowd=crowd)
                if seen is not None and abs(seen) >= 0.5 * radius:
                    a_on_top = seen > 0.0  # the chain's heights, where it came from hiding, are no evidence
            up, low = (fa, fb) if a_on_top else (fb, fa)
            new_held.append(HeldCrossing(up, low, 0, 1 if match is None else match.age + 1, against))
            gap = _at(V[:, 2], up) - _at(V[:, 2], low)
            need = 2.0 * radius - gap
            if need <= 1e-9:
                continue
            wu, wl = _at(w, up), _at(w, low)
            bu = np.clip(1.0 - np.abs(k - up) / (drape + 1.0), 0.0, 1.0)
            bl = np.clip(1.0 - np.abs(k - low) / (drape + 1.0), 0.0, 1.0)
            # the bumps are 1 at the crossing only at a node: scale so the gap opens exactly there
            su, sl = _at(bu, up), _at(bl, low)
            V[:, 2] += need * (wu / (wu + wl)) * bu / max(su, 1e-9)
            V[:, 2] -= need * (wl / (wu + wl)) * bl / max(sl, 1e-9)
            pushed = True
        if not pushed:
            break
    # a held crossing the chain does not cross at this frame (an arm over it, a chain that
    # wavers there) is remembered for KEEP_UNSEEN frames: where it comes back it keeps its order
    new_held += [
        HeldCrossing(c.a, c.b, c.unseen + 1, c.age, c.against)
        for c in established
        if id(c) not in used and c.unseen < KEEP_UNSEEN
    ]
    return V @ R, new_held
