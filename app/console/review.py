"""The Review panel: the task's failures (time, step, best similarity, recovery moves); the picked
one's rope and cloud drawn from above in the panel itself, beside the step it came nearest to as
taught (the shared 3D scene shows a failure only while its recovery is replayed or taught, so a
failure's rope is never left over a live rope on another tab); its recovery replayed by
translucent arms, renamed or deleted, the failure deleted (deleting asks first).

A replay moves only the drawing: the arms of ``Scene.ghosts`` follow each recovery move's
trajectories as the cell would run them (:func:`replay_frames`), the cell stands still."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime

import numpy as np

import ropecpd
from app.cell import ARMS, KinematicCell, Kinematics, Table
from app.console.arms import FINGER_OPEN
from app.console.panel import Desk, Panel
from app.console.scene import COLOURS
from server.library import LibraryError
from server.security import check_name

REPLAY_SPEED = 0.25
"""Tool speed of a replayed recovery, m/s (the simulated cell's ``move_speed``)."""
REPLAY_FPS = 20.0
"""Frames per second of a replay."""
LISTED = 12
"""Failures listed in the panel, newest first."""
PICTURE = (360, 252)
"""Width and height of the panel's top view of a failure, pixels."""


def top_view(
    table: Table,
    ropes: list[tuple[np.ndarray, tuple[int, int, int]]],
    cloud: np.ndarray | None = None,
    size: tuple[int, int] = PICTURE,
) -> np.ndarray:
    """(H, W, 3) uint8: the table from above (+x to the right, +y up: the left arm's side at the
    top), a cloud's points in grey and each rope (N, 3) as a line in its colour."""
    from PIL import Image, ImageDraw, ImageFont

    w, h = size
    hx, hy = table.half
    margin = 14

    def px(points: np.ndarray) -> list[tuple[float, float]]:
        p = np.asarray(points, float)[:, :2]
        u = margin + (p[:, 0] + hx) / (2 * hx) * (w - 2 * margin)
        v = margin + (hy - p[:, 1]) / (2 * hy) * (h - 2 * margin)
        return list(zip(u.tolist(), v.tolist(), strict=True))

    image = Image.new("RGB", (w, h), (250, 250, 248))
    draw = ImageDraw.Draw(image)
    draw.rectangle(px(np.array([[-hx, hy], [hx, -hy]])), outline=COLOURS["table"], width=2)
    font = ImageFont.load_default(size=11)
    draw.text((margin + 2, 0), "left arm", fill=(90, 90, 90), font=font)
    draw.text((margin + 2, h - margin), "right arm", fill=(90, 90, 90), font=font)
    if cloud is not None and len(cloud):
        draw.point(px(cloud), fill=(175, 175, 175))
    for rope, colour in ropes:
        if len(rope) >= 2:
            draw.line(px(rope), fill=colour, width=3, joint="curve")
    return np.asarray(image)


@dataclass(frozen=True)
class ReplayFrames:
    """A taught scenario's trajectories as the arms move along them, frame by frame.

    times: (T,) seconds from the start. joints: {arm: (T, 8)} the URDF configuration (7 joints,
    then the finger) of each frame. tools: {arm: (T, 3)} the tool position each frame aims at,
    metres. missed: {arm: frames where IK found no solution (the arm holds its last pose)}.
    Arms without waypoints are not in the dicts.
    """

    times: np.ndarray
    joints: dict[str, np.ndarray]
    tools: dict[str, np.ndarray]
    missed: dict[str, int]


def replay_frames(
    trajectories: Mapping[str, ropecpd.Trajectory],
    kinematics: Callable[[str], Kinematics],
    start: dict[str, np.ndarray],
    *,
    speed: float = REPLAY_SPEED,
    fps: float = REPLAY_FPS,
    spacing: float = 0.005,
) -> ReplayFrames:
    """Frames of both arms moving along their trajectories at once, each arm on its own time:
    positions interpolated linearly and rotations slerped between waypoints
    (``ropecpd.Trajectory.sample``), the tool at ``speed`` m/s, gripper commands from the
    waypoint on; joint angles by inverse kinematics from ``start`` {arm: (7,)} on.

    trajectories: a scenario's {arm: ropecpd.Trajectory}; kinematics(arm): the arm's
    ``app.cell.Kinematics``."""
    arms = {arm: tr for arm, tr in trajectories.items() if len(tr)}
    if not arms:
        raise ValueError("the scenario has no waypoints to replay")
    samples, lengths = {}, {}
    for arm, tr in arms.items():
        s = tr.sample(spacing=spacing)
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(s.positions, axis=0), axis=1))])
        samples[arm], lengths[arm] = s, along
    duration = max(max(a[-1] for a in lengths.values()) / speed, 0.5)
    times = np.arange(0.0, duration + 0.5 / fps, 1.0 / fps)
    joints, tools, missed = {}, {}, {}
    for arm, s in samples.items():
        kin, along = kinematics(arm), lengths[arm]
        q = np.asarray(start[arm], float)
        qs, ps, miss = [], [], 0
        for t in times:
            k = int(np.clip(np.searchsorted(along, speed * t, side="right") - 1, 0, len(along) - 1))
            nxt = min(k + 1, len(along) - 1)
            gap = along[nxt] - along[k]
            u = 0.0 if gap <= 0 else float(np.clip((speed * t - along[k]) / gap, 0.0, 1.0))
            p = (1 - u) * s.positions[k] + u * s.positions[nxt]
            R = s.rotations[nxt] if u > 0.5 else s.rotations[k]
            sol = kin.ik(p, R, q0=q)
            if sol.success:
                q = np.asarray(sol.q, float)
            else:
                miss += 1
            finger = FINGER_OPEN if s.grippers[k] == "open" else 0.0
            qs.append(np.concatenate([q, [finger]]))
            ps.append(p)
        joints[arm], tools[arm], missed[arm] = np.array(qs), np.array(ps), miss
    return ReplayFrames(times, joints, tools, missed)


class ReviewPanel(Panel):
    """The Review tab's controls; start_recovery(failure_id) begins teaching a recovery for a
    failure."""

    def __init__(self, desk: Desk, start_recovery: Callable[[str], None]):
        super().__init__(desk)
        self.start_recovery = start_recovery
        self.replaying: ReplayFrames | None = None
        """The frames of the last move replayed."""
        self.replay_frame = -1
        """The last frame of it drawn."""
        gui, control = desk.gui, desk.actions.control
        self.failure_pick = control(gui.add_dropdown("Failure", options=["-"], initial_value="-"))
        self.failure_pick.on_update(desk.actions.guard(lambda _: self.draw_picture()))
        self.picture = gui.add_image(
            top_view(self.scene.table, []), label="The failure, from above", format="png"
        )
        self.caption = gui.add_markdown("")
        self.failure_text = gui.add_markdown("No failures.")
        buttons = gui.add_button_group("", options=["teach recovery", "replay"])
        control(buttons, lambda e: self.review(e.target.value))
        self.relabel = control(gui.add_text("Recovery name", initial_value=""))
        recovery = gui.add_button_group("Recovery", options=["relabel", "delete"])
        control(recovery, lambda e: self.edit_recovery(e.target.value))
        control(gui.add_button("Delete failure"), lambda _: self.ask_delete_failure())
        self.refresh()

    def refresh(self) -> None:
        """The failure picker and the table, from the library."""
        task = self.library.tasks.get(self.task())
        failures = [] if task is None else list(task.failures.values())
        options = [f.id for f in reversed(failures)] or ["-"]
        self.failure_pick.options = options
        if self.failure_pick.value not in options:
            self.failure_pick.value = options[0]
        self.failure_text.content = self.failure_table()
        self.draw_picture()

    def draw_picture(self) -> None:
        """The picked failure from above in the panel: its cloud, its tracked rope, and the step
        it came nearest to as taught (nothing picked: the bare table)."""
        task = self.library.tasks.get(self.task())
        fid = self.failure_pick.value
        f = None if task is None else task.failures.get(fid)
        if f is None:
            self.picture.image = top_view(self.scene.table, [])
            self.caption.content = ""
            return
        step = task.find(f.best_step)
        ropes = [] if step is None else [(step.state, COLOURS["goal"])]
        self.picture.image = top_view(self.scene.table, [*ropes, (f.state, COLOURS["failure"])], f.cloud)
        near = "" if step is None else f"; green: `{f.best_step}` as taught, {f.best_similarity:.0%} like it"
        why = f" ({f.detail})" if f.detail else ""
        self.caption.content = f"Purple: `{fid}`'s rope, grey its cloud{near}. A {f.kind} failure{why}."

    def failure_table(self) -> str:
        task = self.library.tasks.get(self.task())
        failures = [] if task is None else list(task.failures.values())
        if not failures:
            return "No failures."
        rows = ["| time | step | best | recovery |", "|---|---|---|---|"]
        for f in reversed(failures[-LISTED:]):
            when = datetime.fromtimestamp(f.time).strftime("%H:%M:%S")
            moves = ", ".join(f.recoveries) or "—"
            rows.append(f"| {when} | {f.best_step} | {f.best_similarity:.0%} | {moves} |")
        return f"**{len(failures)} failure(s)** of `{self.task()}`\n\n" + "\n".join(rows)

    def hide_failure(self) -> None:
        """The failure's rope and cloud out of the 3D scene (what is picked stays picked)."""
        self.scene.show_failure(None)

    def show_failure(self, failure_id: str | None = None) -> None:
        """A failure's rope and cloud in the 3D scene, for a replay or a recovery being taught
        (default: the picked one; '-' hides them); hidden when the next action starts."""
        fid = failure_id or self.failure_pick.value
        if fid == "-":
            self.scene.show_failure(None)
            return
        f = self.library.failure(self.task(), fid)
        self.scene.show_failure(f.state, f.cloud)

    def review(self, what: str) -> None:
        """'teach recovery' or 'replay' the picked failure."""
        fid = self.failure_pick.value
        if fid == "-":
            raise ValueError("no failure selected")
        if what == "teach recovery":
            self.start_recovery(fid)
        elif what == "replay":
            self.actions.start("Replaying the recovery", lambda: self.replay(fid), drives_cell=False)

    # ---- replay

    def replay(self, failure_id: str, speed: float = REPLAY_SPEED) -> str:
        """Show the failure (its rope and cloud) and replay the recovery taught for it, move after
        move: the arms, drawn translucent over the real ones, move along each move's trajectories
        at ``speed`` m/s and act their grippers, the tools marked; the cell itself does not move.
        Stops at the next frame after Stop."""
        task = self.task()
        moves = self.library.recovery_moves(task, failure_id)
        if not moves:
            raise ValueError(f"no recovery was taught for {failure_id}: teach one first")
        cell = self.station.cell
        if not isinstance(cell, KinematicCell):
            raise ValueError("this cell has no kinematics to pose the arms of a replay")
        with self.station.lock:
            start = {arm: cell.joints(arm).positions.copy() for arm in ARMS}
        self.show_failure(failure_id)  # in the scene while the replay runs
        said = []
        try:
            for step in moves:
                if self.actions.stopping.is_set():
                    break
                trajectories = step.trajectories  # {arm: ropecpd.Trajectory}
                frames = replay_frames(trajectories, cell.kinematics, start, speed=speed)
                self.play([tr.positions for tr in trajectories.values()], frames)
                start.update({arm: q[-1][:7] for arm, q in frames.joints.items()})
                missed = sum(frames.missed.values())
                arms = ", ".join(f"{arm} {len(trajectories[arm])}" for arm in frames.joints)
                note = f"; {missed} frame(s) out of the arms' reach held the last pose" if missed else ""
                said.append(f"{step.name!r}: waypoints {arms}, {frames.times[-1]:.1f} s{note}")
        finally:
            self.hide_failure()
        return "recovery " + "; then ".join(said)

    def play(self, paths: list[np.ndarray], frames: ReplayFrames) -> None:
        """Draw one move of a replayed recovery: its taught paths (K, 3) per arm, and the ghost
        arms moving along them."""
        self.scene.draw_path(paths)
        self.replaying = frames
        shown = list(frames.joints)
        ghosts, tools = self.scene.ghosts, self.scene.tools
        try:
            for arm in shown:
                ghosts[arm].update(frames.joints[arm][0])
                ghosts[arm].visible = tools[arm].visible = True
            began = time.monotonic()
            for k, t in enumerate(frames.times):
                if self.actions.stopping.is_set():
                    break
                for arm in shown:
                    ghosts[arm].update(frames.joints[arm][k])
                    tools[arm].position = frames.tools[arm][k]
                self.replay_frame = k
                self.actions.show_progress(100.0 * (k + 1) / len(frames.times))
                time.sleep(max(0.0, began + t - time.monotonic()))
            time.sleep(0.5)  # the last pose, a moment
        finally:
            for arm in shown:
                ghosts[arm].visible = tools[arm].visible = False

    # ---- renaming and deleting

    def edit_recovery(self, what: str) -> None:
        """'delete' the picked failure's recovery (every move), or 'relabel' it: the first move
        takes the typed name, move k the name with ``-k``."""
        task_name, fid = self.task(), self.failure_pick.value
        f = self.library.failure(task_name, fid) if fid != "-" else None
        if f is None or f.recovery is None:
            raise ValueError("select a failure that has a recovery")
        moves = list(f.recoveries)
        notify = self.actions.notices.notify
        if what == "delete":  # the whole recovery, last move first, once the operator says so

            def delete() -> None:
                for name in reversed(moves):
                    self.library.delete_recovery(task_name, name)
                notify("Deleted", f"recovery {', '.join(moves)} of {fid}: the failure is open again")
                self.refresh()

            self.actions.confirm(
                "Delete the recovery?",
                f"Recovery {', '.join(f'`{m}`' for m in moves)} of `{fid}` leaves the library and planning.",
                "Delete it",
                delete,
            )
            return
        else:
            name = self.relabel.value.strip()
            if not name:
                raise ValueError("type the recovery's new name in 'Recovery name' first")
            new = [name] + [f"{name}-{k}" for k in range(2, len(moves) + 1)]
            task = self.library.task(task_name)
            for old, n in zip(moves, new, strict=True):  # refused before any move is renamed
                check_name(n, "recovery name")
                if n != old and task.find(n) is not None:
                    raise LibraryError(409, f"task {task_name!r} has a step or recovery named {n!r} already")
            for old, n in zip(moves, new, strict=True):
                self.library.rename_recovery(task_name, old, n)
            notify("Renamed", f"recovery {', '.join(moves)} of {fid} is now {', '.join(new)}")
        self.refresh()

    def ask_delete_failure(self) -> None:
        """Delete the picked failure (and its recovery, if it has one), once the operator says so."""
        task_name, fid = self.task(), self.failure_pick.value
        if fid == "-":
            raise ValueError("no failure selected")
        f = self.library.failure(task_name, fid)
        also = f" and its recovery {', '.join(f'`{m}`' for m in f.recoveries)}" if f.recoveries else ""

        def delete() -> None:
            self.library.delete_failure(task_name, fid, recoveries=True)
            self.hide_failure()
            self.refresh()
            self.actions.notices.notify("Deleted", f"failure {fid}{also.replace('`', '')}")

        self.actions.confirm(
            "Delete the failure?", f"Failure `{fid}`{also} leaves the library.", "Delete it", delete
        )
