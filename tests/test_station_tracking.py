"""The console's and the repeat loop's tracking (app.teaching.Station) on a real SimCell: the
cell's depth image, the held nodes anchored to the hand, the rope's model from the cell."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import ropecpd
from app.cell import Cell, DepthCell, GraspCell, Waypoint
from app.sim import SimCell
from app.teaching import Station, tool_down


@pytest.fixture(scope="module")
def cell() -> SimCell:
    c = SimCell(seed=1, shape="s")
    yield c
    c.close()


class PlainCell:
    """A cell with only the ``app.cell.Cell`` protocol: no depth image, no grasp poses, no hints."""

    def __init__(self, cell: SimCell):
        self._cell = cell

    arms = property(lambda self: self._cell.arms)
    time = property(lambda self: self._cell.time)

    def __getattr__(self, name: str) -> Any:
        if name in ("cloud_and_view", "cloud_and_depth", "grasp_pose", "tracking_hints", "config"):
            raise AttributeError(name)
        return getattr(self._cell, name)


class ForwardingCell:
    """A wrapper that forwards everything to the cell, as the console's camera mirror does."""

    def __init__(self, cell: SimCell):
        self._cell = cell

    def __getattr__(self, name: str) -> Any:
        return getattr(self._cell, name)


def _error(nodes: np.ndarray, truth: np.ndarray) -> float:
    """Mean node error (m) for the chain taken in the order that fits (initialize picks an end)."""
    forward, backward = (float(np.linalg.norm(n - truth, axis=1).mean()) for n in (nodes, nodes[::-1]))
    return min(forward, backward)


def _drag(station: Station, cell: SimCell, chunk: int = 3) -> tuple[list[float], list[dict], list[bool]]:
    """Grasp the rope in its middle with the left arm, drag it 30 cm along the table and let go,
    running the sampled trajectory ``chunk`` samples at a time as ``Repeater.execute`` does and
    observing after each. Returns the error, the station's holds and the grasp per frame."""
    station.observe()
    for _ in range(3):
        station.step(1.0 / 30.0)
        station.observe()
    R = tool_down("left")
    g = cell.ground_truth()[25] + [0.0, 0.0, 0.004]
    path = [
        (g + [0, 0, 0.08], "open"),
        (g, "open"),
        (g, "closed"),
        (g + [0, 0, 0.03], "closed"),
        (g + [0.15, -0.1, 0.03], "closed"),
        (g + [0.2, -0.2, 0.03], "closed"),
        (g + [0.0, -0.25, 0.01], "closed"),
        (g + [0.0, -0.25, 0.01], "open"),
    ]
    tr = ropecpd.Trajectory.from_poses(
        "left", np.array([p for p, _ in path]), np.array([R] * len(path)), [w for _, w in path]
    )
    s = tr.sample(spacing=0.04)
    samples = [Waypoint("left", s.positions[k], s.rotations[k], s.grippers[k]) for k in range(len(s))]
    errors, holds, held = [], [], []
    for a in range(0, len(samples), chunk):
        assert cell.execute({"left": samples[a : a + chunk]}).ok
        obs = station.observe()
        errors.append(_error(obs.nodes, cell.ground_truth()))
        holds.append({arm: dict(h.offsets) for arm, h in station.holds.items()})
        held.append(cell.holding("left"))
    return errors, holds, held


def test_station_tracks_with_the_cells_rope_model_depth_and_grasp_poses(cell: SimCell) -> None:
    cell.reset(1, "s")
    station = Station(cell)
    cfg = station.tracker.config
    assert isinstance(cell, Cell) and isinstance(cell, DepthCell) and isinstance(cell, GraspCell)
    # the nodes are capsule centres: the rope goes on half a capsule past each end node
    assert cfg.end_inset == pytest.approx(0.5)
    assert cfg.radius == cell.config.rope_radius and cfg.camera == tuple(cell.config.camera.eye)
    obs = station.observe()
    assert _error(obs.nodes, cell.ground_truth()) < 0.005  # end nodes at the capsule centres
    assert station.tracker.rest_length == pytest.approx(0.98, abs=0.01)


def test_a_drag_is_tracked_with_the_held_nodes_anchored_until_the_gripper_opens(cell: SimCell) -> None:
    cell.reset(1, "s")
    station = Station(cell)
    errors, holds, held = _drag(station, cell)
    assert any(held) and not held[-1]
    for h, is_held in zip(holds, held, strict=True):
        assert bool(h) == is_held  # a hold exactly while the cell holds the rope
        if is_held:
            nodes = sorted(h["left"])
            assert len(nodes) == 3 and nodes[2] - nodes[0] == 2
    # the held node is the capsule the gripper took (either end of the chain may come first)
    middle = sorted(next(h for h in holds if h)["left"])[1]
    assert middle in (25, 24) or 49 - middle in (25, 24)
    # while held the estimate follows the rope (without the anchors and the depth image the
    # mean error over these frames was about 10 cm)
    during = [e for e, is_held in zip(errors, held, strict=True) if is_held]
    assert np.mean(during) < 0.03


def test_a_cell_with_only_the_cell_protocol_is_tracked_from_its_clouds(cell: SimCell) -> None:
    cell.reset(1, "s")
    plain = PlainCell(cell)
    assert isinstance(plain, Cell) and not isinstance(plain, DepthCell)
    station = Station(plain)  # type: ignore[arg-type]
    assert station.tracker.config.end_inset == 0.0 and station.tracker.config.radius is None
    errors, holds, held = _drag(station, cell)
    # the hold starts from the tool pose when the station first sees it and ends on release
    assert [bool(h) for h in holds] == held and any(held)
    assert np.all(np.isfinite(errors)) and errors[0] < 0.02


def test_a_forwarding_wrapper_does_not_pass_the_cells_depth_off_as_its_own(cell: SimCell) -> None:
    cell.reset(1, "s")
    station = Station(ForwardingCell(cell))  # type: ignore[arg-type]
    calls: list[str] = []
    wrapped = station.cell
    original = cell.cloud_and_view

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append("cloud_and_view")
        return original(*args, **kwargs)

    cell.cloud_and_view = spy  # type: ignore[method-assign]
    try:
        station.observe()
        station.observe()
    finally:
        del cell.cloud_and_view
    assert calls == [] and wrapped is station.cell
    # the hints (the rope's model) are the cell's all the same
    assert station.tracker.config.end_inset == pytest.approx(0.5)
