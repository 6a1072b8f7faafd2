"""What each of the console's panels (Teach, Repeat, Review) works with."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import viser

from app.console.actions import Actions
from app.console.scene import Scene
from app.teaching import Station
from server.library import Library


@dataclass(frozen=True)
class Desk:
    """The GUI a panel builds its controls in (inside the tab the caller opened), the scene, the
    actions (clicks, notifications), the station and the task library, and task(): the name of
    the task the panels work on now."""

    gui: viser.GuiApi
    scene: Scene
    actions: Actions
    station: Station
    library: Library
    task: Callable[[], str]


class Panel:
    """A panel over a :class:`Desk` (its parts as attributes)."""

    def __init__(self, desk: Desk):
        self.gui, self.scene, self.actions = desk.gui, desk.scene, desk.actions
        self.station, self.library, self.task = desk.station, desk.library, desk.task
