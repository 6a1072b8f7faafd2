"""A task says how its rope is tracked (``server.library.TRACKERS``): the library keeps it in the
task's file, and the station, the teaching path and the task loop track with it."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.loop import Repeater
from app.sim import SimCell
from app.teaching import Station
from server.library import Library, LibraryError, read_task


def test_the_library_keeps_a_tasks_tracker_setting(tmp_path: Path) -> None:
    library = Library(tmp_path).load()
    task = library.set_tracker("knotted", "crossing")  # a new task: made, before any step
    assert task.tracker == "crossing"
    assert read_task(tmp_path / "knotted.mcap").tracker == "crossing"
    assert Library(tmp_path).load().task("knotted").tracker == "crossing"
    with pytest.raises(LibraryError, match="unknown tracker setting"):
        library.set_tracker("knotted", "psychic")


def test_the_loop_tracks_with_the_tasks_setting_and_the_station_keeps_a_given_tracker(tmp_path: Path) -> None:
    library = Library(tmp_path).load()
    library.set_tracker("knotted", "plain")
    with SimCell(seed=1, shape="straight") as cell:
        station = Station(cell)  # the default: through its own crossings
        assert station.tracker.config.kernel == "auto" and station.tracker.config.over_under
        repeater = Repeater(station, library)
        assert repeater.track_for("knotted")
        assert station.tracker.config.kernel == "euclidean" and not station.tracker.config.over_under
        assert not repeater.track_for("knotted")  # the same setting: the tracker stays
        given = Station(cell, station.tracker)
        assert not given.configure({})  # a tracker given to the station is kept
