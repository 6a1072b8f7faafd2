"""The operator console: the cell, the service and a viser UI in one process (``ropecpd console``).

::

    console = Console.start(host="127.0.0.1", port=8080, service_port=8081, task=None)
    console.url        # the address to open
    console.rate       # scene updates per second over the last second
    console.close()

Grouped the way viser groups its own API (``server.scene``, ``server.gui``), a file per concern:

- ``scene.py``: the 3D scene, every handle built once and updated in place (``arms.py``: the
  arms' URDF drawing); ``live.py``: the loop that keeps it live (step the cell, take a cloud,
  track, draw);
- ``teach.py``, ``repeat.py`` (with the recovery modal), ``review.py`` (with the replay): the
  three panels, over :mod:`app.teaching` (state) and ``server.library`` (files);
- ``actions.py``: every click checked and its errors shown, long actions one at a time on a
  worker thread (one lock, taken without waiting); ``notices.py``: notifications;
  ``auth.py``: the token;
- ``camera.py``: the console's camera (the cell's clouds through the mirror renderer).

This module starts them and composes them: :class:`Console` and :func:`run`. The service
(FastAPI, OpenAPI at ``/docs``) runs in a uvicorn thread on ``service_port`` and shares the
console's task library. What the cell offers beyond ``app.cell.Cell`` is read from the Protocols
of ``app.cell`` (``TableCell``, ``KinematicCell``, ``ClosableCell``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from app.cell import (
    ARMS,
    TABLE,
    Cell,
    ClosableCell,
    ImageCell,
    JointState,
    KinematicCell,
    RestingCell,
    TableCell,
)
from app.console.actions import Actions
from app.console.auth import Auth, console_token
from app.console.camera import CameraCell
from app.console.live import LiveView
from app.console.notices import Notices
from app.console.panel import Desk
from app.console.repeat import TRIAL, RepeatPanel, lay_rope, similarity_html
from app.console.review import ReplayFrames, ReviewPanel, replay_frames
from app.console.scene import GIZMO_SCALE, Scene, SceneUpdate
from app.console.teach import TeachPanel
from app.console.view import HOW_TO, ViewPanel
from app.sim.camera import CameraModel
from app.sim.cell import SimCell, SimConfig
from app.stream import CellStream
from app.teaching import Observation, Repeater, RepeatPlan, Station, StepReport, TeachSession
from server.library import TRACKERS
from server.security import check_name
from server.settings import Settings

if TYPE_CHECKING:
    from server.service import Service

__all__ = [
    "CAMERA",
    "GIZMO_SCALE",
    "HEADLESS_CHROMIUM_ARGS",
    "CameraCell",
    "Console",
    "ReplayFrames",
    "SceneUpdate",
    "replay_frames",
    "run",
    "similarity_html",
]

log = logging.getLogger("ropecpd.console")

DEFAULT_TASK = "demo"
ARM_STATUS_SECONDS = 0.25
"""How often the arms' line (holding the rope, parked) is written, seconds."""
CAMERA = CameraModel(width=680, height=510)
"""The console's simulated camera: about 5,000 rope points per cloud (the cell's default 320 x 240
gives about 1,200)."""
HEADLESS_CHROMIUM_ARGS = [  # a headless Chromium showing the console: software WebGL, no background traffic
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


class Console:
    """The viser console over one station (cell + tracker), one task library and the service.

    Its parts: ``scene`` (:class:`~app.console.scene.Scene`), ``live`` (the scene loop),
    ``actions``, ``notices``, ``auth``, and the panels ``teach_panel``, ``repeat_panel`` and
    ``review_panel``; the state they drive is ``teach`` (``app.teaching.TeachSession``) and
    ``repeater`` (``app.teaching.Repeater``) over ``station`` and ``library``."""

    def __init__(
        self,
        server: viser.ViserServer,
        station: Station,
        service: Service,
        *,
        task: str | None = None,
        token: str = "",
        url: str = "",
        stream: CellStream | None = None,
    ):
        self.server = server
        self.station = station
        self.service = service
        self.library = service.library
        self.url = url
        self.service_url = ""
        self._api: Any = None  # the service's uvicorn server, when started here
        self.task = task or next(iter(sorted(self.library.tasks)), DEFAULT_TASK)
        """The task the panels teach, repeat and review."""
        if self.task in self.library.tasks:  # track its rope as the task asks
            station.configure(TRACKERS[self.library.tasks[self.task].tracker])
        self._arms_shown = 0.0  # when the arms' line was written last (time.monotonic())
        self.stream = stream
        """The cell streamed live to Foxglove (``ropecpd console --foxglove``), or None."""
        self.foxglove_url = ""
        cell = station.cell
        self.auth = Auth(token)
        self.notices = Notices(server)
        self.scene = Scene(server, cell.table if isinstance(cell, TableCell) else TABLE, _bases(cell))
        self.teach = TeachSession(station, self.library)
        self.frame_period = _frame_period(cell)
        """The camera's frame period, seconds: the live view takes a frame at most once a period,
        and the rope is tracked every period of the cell's clock while the arms execute (every
        frame the camera gives; ``ropecpd repeat`` tracks every ``app.loop.FRAME_EVERY_MOVING``)."""
        self.repeater = Repeater(
            station,
            self.library,
            frame_every=self.frame_period,
            on_frame=self.draw_observation,
            on_plan=self._on_plan,
            on_progress=lambda p: self.repeat_panel.show_progress(p),
            after_step=self._after_step,
        )
        gui = server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.status = gui.add_markdown("**RopeCPD** starting…")
        self.arm_status = gui.add_markdown("")
        """Each arm: whether it holds the rope, whether it is parked (kept while the arms move)."""
        self.actions = Actions(
            self.auth, self.notices, gui.add_progress_bar(0.0, visible=False, animated=True)
        )
        actions = self.actions
        actions.gui = gui
        self.task_dropdown = actions.control(
            gui.add_dropdown(
                "Task", options=sorted(set(self.library.tasks) | {self.task}), initial_value=self.task
            ),
            lambda _: self.choose_task(self.task_dropdown.value),
            click=False,
        )
        with gui.add_form(None) as form:  # Enter in the field, or the button, creates the task
            self.new_task = gui.add_text("New task", initial_value="", hint="type a name, then Enter")
            create = gui.add_button("Create task")
        actions.control(create, lambda _: self._on_new_task())
        actions.control(self.new_task)
        form.on_submit(actions.idle(lambda _: self._on_new_task()))

        def task_now() -> str:
            return self.task

        desk = Desk(gui, self.scene, self.actions, station, self.library, task_now)
        self.tabs = gui.add_tab_group()
        with self.tabs.add_tab("How to"):  # what a first visit sees; one click away afterwards
            gui.add_markdown(HOW_TO)
        with self.tabs.add_tab("Teach"):
            self.teach_panel = TeachPanel(desk, self.teach, self._on_saved)
        with self.tabs.add_tab("Repeat"):
            self.repeat_panel = RepeatPanel(
                desk,
                self.repeater,
                start_recovery=self.start_recovery,
                on_failure=lambda: self.review_panel.refresh(),
                redraw=self.redraw,
            )
        with self.tabs.add_tab("Review"):
            self.review_panel = ReviewPanel(desk, self.start_recovery)
        with gui.add_folder("View", expand_by_default=False):
            self.view = ViewPanel(desk)
        # keyboard (viser's command palette): undo and redo of waypoint edits, Escape stops
        undo = actions.control(gui.add_command("Undo waypoint edit", hotkey="Z", modifier="cmd/ctrl"))
        undo.on_trigger(actions.idle(lambda _: self.teach_panel.undo()))
        redo = actions.control(gui.add_command("Redo waypoint edit", hotkey="Z", modifier="cmd/ctrl+shift"))
        redo.on_trigger(actions.idle(lambda _: self.teach_panel.undo(redo=True)))
        gui.add_command("Stop the arms", hotkey="escape").on_trigger(
            actions.guard(lambda _: self.repeat_panel.stop())
        )
        actions.on_start.append(self.review_panel.hide_failure)  # a failure's rope: in Review only
        self.scene.draw_goal(self._goal())
        self.scene.draw_arms(self._joints(), force=True)
        server.on_client_connect(self._on_connect)
        self.live = LiveView(
            station,
            self.draw_observation,
            self._show_status,
            lambda: self.scene.rate,
            self.actions.driving,
            self.notices.error,
            period=self.frame_period,
        )
        self.live.start()

    # ---- life cycle

    @classmethod
    def start(
        cls,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        service_port: int | None = None,
        task: str | None = None,
        recordings: Path | None = None,
        cell: Cell | None = None,
        seed: int = 0,
        shape: str = TRIAL,
        mirror_camera: bool = True,
        camera_pipeline: bool = True,
        foxglove: int | None = None,
        foxglove_frame: str = "world",
        foxglove_clock: str = "wall",
    ) -> Console:
        """Start the cell, the service (uvicorn thread) and the viser server; raises
        ``ValueError`` for a host beyond loopback without ``$ROPECPD_TOKEN``.

        cell: default a ``SimCell`` with the console's camera (``CAMERA``), its rope of ``shape``
        from ``seed`` (``"trial"``: the training rope bent, turned and shifted as ``ropecpd repeat``
        lays it, which a shipped task's first step matches). mirror_camera: take a
        ``SimCell``'s clouds through :class:`CameraCell` (False: ``SimCell.cloud`` itself);
        camera_pipeline: the scene loop's clouds rendered in a child process meanwhile.
        foxglove: stream the cell and the service live to Foxglove on ``ws://127.0.0.1:PORT``
        (``server.live``, loopback only whatever ``host``; 0: any free port; ``RuntimeError``
        when it is taken), its world frame named ``foxglove_frame``, its messages stamped with
        the ``"wall"`` clock or the ``"cell"``'s simulated time."""
        import uvicorn

        from server.app import create_app
        from server.service import Service

        token = console_token(host)
        service_port = port + 1 if service_port is None else service_port
        settings = Settings.from_env(host=host, port=service_port, recordings_dir=recordings)
        if cell is None:
            first = "straight" if shape == TRIAL else shape
            cell = SimCell(SimConfig(camera=CAMERA), seed=seed, shape=first)  # type: ignore[arg-type]
            if shape == TRIAL:  # a rope the task's first step can match, as ``ropecpd repeat`` lays
                lay_rope(cell, seed, TRIAL)
        if mirror_camera and isinstance(cell, SimCell):
            cell = CameraCell(cell, pipeline=camera_pipeline)
        stream = None
        if foxglove is not None:
            try:
                stream = _live_stream(cell, foxglove, foxglove_frame, foxglove_clock)
            except BaseException:
                if isinstance(cell, ClosableCell):
                    cell.close()
                raise
        service = Service.start(settings, live=None if stream is None else stream.out)
        if task is not None and task not in service.library.tasks:
            log.warning("task %r is not in the library yet: teaching it creates it", task)
        config = uvicorn.Config(
            create_app(settings, service),
            host=host,
            port=service_port,
            log_level="warning",
            ws="websockets-sansio",
        )
        api = uvicorn.Server(config)
        api.install_signal_handlers = lambda: None  # type: ignore[method-assign]
        threading.Thread(target=api.run, name="service", daemon=True).start()
        station = Station(cell)
        station.observe()
        server = viser.ViserServer(host=host, port=port, label="RopeCPD", verbose=False)
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        console = cls(
            server, station, service, task=task, token=token, url=f"http://{shown}:{port}", stream=stream
        )
        console._api = api
        console.service_url = f"http://{shown}:{service_port}"
        if stream is not None:
            console.foxglove_url = stream.out.url
        return console

    def close(self) -> None:
        """Stop the loop, any action, the service and the viser server; close the cell."""
        self.live.stopped.set()
        self.repeater.stop()
        self.actions.close()
        self.live.close()
        if self._api is not None:
            self._api.should_exit = True
        self.server.stop()
        self.service.close()
        cell = self.station.cell
        if isinstance(cell, ClosableCell):
            with self.station.lock:
                cell.close()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        self.scene.place_camera(client)
        self.auth.greet(client)

    # ---- the live frame

    def _joints(self) -> dict[str, JointState]:
        with self.station.lock:
            return {arm: self.station.cell.joints(arm) for arm in ARMS}

    def draw_observation(self, obs: Observation) -> None:
        """Put a frame in the scene: its cloud, the rope tracked in it, the arms as they stand;
        and stream it, with the camera's image, when the console streams to Foxglove."""
        cell = self.station.cell
        captured = cell.captured(obs.cloud.time) if isinstance(cell, CameraCell) else None
        joints = self._joints()
        self.scene.draw(obs, joints, captured)
        now = time.monotonic()
        if now - self._arms_shown >= ARM_STATUS_SECONDS:  # while the arms execute as well
            self._arms_shown = now
            self.arm_status.content = self.arms_text()
        if self.stream is not None:
            wants_image = self.stream.wants_image
            if isinstance(cell, CameraCell):
                cell.stream_images = wants_image  # the camera's pipeline sends images while watched
            image = cell.last_image() if wants_image and isinstance(cell, ImageCell) else None
            self.stream.frame(obs, joints, image)

    def _on_plan(self, rp: RepeatPlan) -> None:
        self.repeat_panel.show_plan(rp)
        if self.stream is not None:
            self.stream.plan(rp)

    def _after_step(self, report: StepReport) -> None:
        if self.stream is not None:
            self.stream.step(report, self.library, self.task)

    def redraw(self) -> None:
        """The station's latest frame and the arms, drawn afresh (after a reset)."""
        self.scene.draw_arms(self._joints(), force=True)
        if self.station.latest is not None:
            self.draw_observation(self.station.latest)

    @property
    def rate(self) -> float:
        """Scene updates per second over the last second."""
        return self.scene.rate

    def _show_status(self, obs: Observation) -> None:
        q = obs.quality
        fit = "" if q is None else (" · fit ok" if q.ok else f" · fit poor: {q.reason}")
        points = len(obs.cloud.points)
        self.status.content = (
            f"`{self.task}` · {self.rate:.0f} updates/s · {points} points · t = {obs.time:.0f} s{fit}"
        )

    # ---- the task, shared by the panels

    def arms_text(self) -> str:
        """Each arm in a line's part: whether it holds the rope, whether it is parked."""
        cell = self.station.cell
        parts = []
        with self.station.lock:
            for arm in ARMS:
                held = "**holds the rope**" if cell.holding(arm) else "holds nothing"
                parked = " · parked" if isinstance(cell, RestingCell) and cell.parked(arm) else ""
                parts.append(f"{arm} arm: {held}{parked}")
        return " · ".join(parts)

    def _goal(self) -> np.ndarray | None:
        task = self.library.tasks.get(self.task)
        return None if task is None else task.goal

    def choose_task(self, name: str) -> None:
        """Teach, repeat and review ``name`` from now on (a new name is a new task)."""
        check_name(name, "task name")
        if name not in self.task_dropdown.options:
            self.task_dropdown.options = [*self.task_dropdown.options, name]
        if self.task_dropdown.value != name:
            self.task_dropdown.value = name
        self.task = name
        known = self.library.tasks.get(name)
        if known is not None:  # track its rope as the task asks (a new task: the default)
            self.station.configure(TRACKERS[known.tracker])
        self.teach_panel.step_name.value = self.teach_panel.next_step_name()
        self.scene.draw_goal(self._goal())
        self.repeat_panel.clear()  # the last task's decision is not this one's
        self.review_panel.hide_failure()
        self.review_panel.refresh()

    def _on_new_task(self) -> None:
        """Create the task typed in "New task" (confirmed: Enter or the button), and empty the field."""
        name = self.new_task.value.strip()
        if not name:
            raise ValueError("type the new task's name first")
        self.choose_task(name)
        self.new_task.value = ""

    def _on_saved(self, task: str) -> None:
        if task not in self.task_dropdown.options:
            self.task_dropdown.options = [*self.task_dropdown.options, task]
        self.review_panel.hide_failure()
        self.review_panel.refresh()

    def start_recovery(self, failure_id: str) -> None:
        """Begin teaching a recovery move for a failure, its rope and cloud shown (the recovery
        modal's button, and Review's); asks first when that drops an unsaved draft."""

        def start() -> None:
            self.teach_panel.start_recovery(failure_id)
            self.review_panel.show_failure(failure_id)

        self.teach_panel.unless_lost(
            "Replace the draft?", "Teaching a recovery drops it", "Drop it and teach", start
        )


def _frame_period(cell: object) -> float:
    """The frame period of the cell's camera, seconds (a cell that does not say: a camera at
    ``CameraModel``'s default rate)."""
    if isinstance(cell, CameraCell):
        camera = cell.camera.camera
    elif isinstance(cell, SimCell):
        camera = cell.config.camera
    else:
        camera = CameraModel()
    return 1.0 / camera.fps


def _bases(cell: object) -> dict[str, np.ndarray]:
    """{arm: (4, 4) world from base} (the identity where the cell gives no kinematics)."""
    if isinstance(cell, KinematicCell):
        return {arm: np.asarray(cell.kinematics(arm).base, float) for arm in ARMS}
    return {arm: np.eye(4) for arm in ARMS}


def _live_stream(cell: Cell, port: int, frame: str, clock: str) -> CellStream:
    """The cell's live stream to Foxglove (``server.live.LiveStream``) on ``port``."""
    from server.live import LiveStream
    from server.topics import now_ns

    if clock not in ("wall", "cell"):
        raise ValueError(f"the clock is 'wall' or 'cell', not {clock!r}")
    stamps = now_ns if clock == "wall" else lambda: round(cell.time * 1e9)
    return CellStream(LiveStream(port, frame=frame, clock=stamps), cell)


def run(args: argparse.Namespace) -> int:
    """``ropecpd console``: start everything, print the address, serve until interrupted."""
    from app.cli import foxglove_port

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("websockets").setLevel(logging.WARNING)
    live = foxglove_port(args)
    streaming = (
        {}
        if live is None
        else {"foxglove": live, "foxglove_frame": args.foxglove_frame, "foxglove_clock": args.foxglove_clock}
    )
    try:
        console = Console.start(host=args.host, port=args.port, task=args.task, **streaming)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"ropecpd console: {exc}", file=sys.stderr)
        return 2
    tasks = ", ".join(sorted(console.library.tasks)) or "none yet (teach one)"
    watch = f"; Foxglove live at {console.foxglove_url}" if console.foxglove_url else ""
    print(
        f"RopeCPD console: open {console.url}  (service {console.service_url}/docs; tasks: {tasks}{watch})",
        flush=True,
    )
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        console.close()
    return 0
