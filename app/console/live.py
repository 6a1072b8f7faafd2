"""The live view: one background thread steps the cell by the wall clock, takes a cloud, tracks
the rope in it and draws the frame, for as long as no action drives the cell."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from app.teaching import Observation, Station

log = logging.getLogger("ropecpd.console")

RATE_LOG_SECONDS = 5.0
"""How often the loop logs its update rate, seconds."""
STATUS_SECONDS = 1.0
"""How often the status line changes, seconds (a steady line for people, not a flicker)."""
MAX_STEP = 0.1
"""The most simulated time one turn of the loop advances the cell by, seconds."""


@dataclass(eq=False)
class LiveView:
    """The scene loop over ``station``. draw(obs) puts a frame in the scene; status(obs) writes
    the status line; rate() gives the updates of the last second. The loop waits while
    ``paused`` is set, and ends when ``stopped`` is (or at :meth:`close`). period: the camera's
    frame period, seconds (``1 / fps``): a turn of the loop starts at most once a period, as a
    camera gives no frame sooner (0: as fast as the loop goes)."""

    station: Station
    draw: Callable[[Observation], None]
    status: Callable[[Observation], None]
    rate: Callable[[], float]
    paused: threading.Event
    on_error: Callable[[str, BaseException], None]
    period: float = 0.0

    def __post_init__(self) -> None:
        self.stopped = threading.Event()
        self._turn = threading.Lock()  # held through a turn of the loop (a frame taken and drawn)
        self._thread = threading.Thread(target=self._run, name="console-loop", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        self.stopped.set()
        if self._thread.is_alive():
            self._thread.join(timeout=timeout)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Pause the loop in this block (a script or a benchmark driving the cell itself); a turn
        under way ends first, so nothing of the loop's is drawn over what the block draws."""
        self.paused.set()
        with self._turn:
            pass
        try:
            yield
        finally:
            self.paused.clear()

    def _observe(self, dt: float) -> Observation | None:
        """Step the cell by dt and track a frame of the camera's pipeline (None: the cell is busy)."""
        lock = self.station.lock
        if not lock.acquire(timeout=0.2):
            return None
        try:
            self.station.cell.step(dt)
            with self.station.following():
                return self.station.observe()
        finally:
            lock.release()

    def _run(self) -> None:
        last_log = last_status = last = time.monotonic()
        while not self.stopped.is_set():
            wait = last + self.period - time.monotonic()  # the camera's next frame
            if wait > 0 and self.stopped.wait(wait):
                break
            now = time.monotonic()
            dt, last = min(now - last, MAX_STEP), now
            if self.paused.is_set():  # an action drives the cell and draws its own frames
                time.sleep(0.02)
                continue
            try:
                with self._turn:
                    obs = None if self.paused.is_set() else self._observe(dt)
                    if obs is not None:
                        self.draw(obs)
                if obs is None:
                    continue
                if now - last_status >= STATUS_SECONDS:
                    self.status(obs)
                    last_status = now
            except Exception as exc:  # noqa: BLE001 - the loop must live on
                self.on_error("Scene update failed", exc)
                time.sleep(0.5)
            if now - last_log > RATE_LOG_SECONDS:
                latest = self.station.latest
                log.info(
                    "scene updates: %.1f /s (cloud %d points)",
                    self.rate(),
                    0 if latest is None else len(latest.cloud.points),
                )
                last_log = now
