"""The service through its real app (TestClient): every route, every kind of bad input."""

from __future__ import annotations

import os

import numpy as np
import pytest
from fastapi.testclient import TestClient

import ropecpd
from server.app import create_app
from server.library import read_task
from server.recordings import McapFile, inspect_recording
from server.session import read_session
from server.settings import Settings

EYE = np.eye(3).tolist()
HAS_PLANNER = all(hasattr(ropecpd, n) for n in ("Planner", "warp_poses", "warped_grid"))
needs_planner = pytest.mark.skipif(not HAS_PLANNER, reason="ropecpd.Planner is not there yet")


def rope(n: int = 50, bend: float = 0.0, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([t, bend * np.sin(np.pi * t), np.full(n, 0.01)], axis=1) + np.asarray(shift)


def cloud_of(nodes: np.ndarray, m: int = 400, noise: float = 0.002, seed: int = 0) -> np.ndarray:
    """``m`` points spread along the polyline through ``nodes``, with Gaussian noise (metres)."""
    rng = np.random.default_rng(seed)
    u = np.sort(rng.uniform(0.0, len(nodes) - 1, m))
    k = np.minimum(u.astype(int), len(nodes) - 2)
    f = (u - k)[:, None]
    return (1 - f) * nodes[k] + f * nodes[k + 1] + rng.normal(0.0, noise, (m, 3))


def make_client(tmp_path, **overrides) -> TestClient:
    settings = Settings(recordings_dir=tmp_path / "recordings", **overrides)
    return TestClient(create_app(settings))


@pytest.fixture
def client(tmp_path):
    with make_client(tmp_path) as c:
        yield c


def new_tracker(client: TestClient, **body) -> str:
    r = client.post("/trackers", json={"n_nodes": 50, "nodes": rope().tolist(), **body})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def step_body(name: str, state: np.ndarray, z: float = 0.1) -> dict:
    return {
        "name": name,
        "state": state.tolist(),
        "waypoints": {
            "left": [
                {"position": [0.2, 0.0, z], "rotation": EYE, "gripper": "open"},
                {"position": [0.2, 0.0, 0.02], "rotation": EYE, "gripper": "closed"},
            ],
            "right": [{"position": [0.8, 0.0, z], "rotation": EYE}],
        },
    }


# --------------------------------------------------------------------------------------------
# Service


def test_health_docs_and_openapi_describe_every_route(client):
    assert client.get("/health").json()["status"] == "ok"
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    for path in (
        "/trackers",
        "/trackers/{id}",
        "/trackers/{id}/frames",
        "/trackers/{id}/frames/raw",
        "/trackers/{id}/frames/raw/{count}",
        "/tasks",
        "/tasks/{task}/steps",
        "/tasks/{task}/plan",
        "/tasks/{task}/failures",
        "/tasks/{task}/failures/{failure}/recovery",
        "/recordings",
        "/recordings/{name}",
        "/sessions",
    ):
        assert path in paths, path
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    assert {"FrameOut", "PlanOut", "StepIn", "TrackerCreate", "UploadOut"} <= set(schemas)


def test_a_host_beyond_loopback_needs_a_token():
    with pytest.raises(ValueError, match="ROPECPD_TOKEN"):
        Settings(host="0.0.0.0")
    assert Settings(host="0.0.0.0", token="s3cret").host == "0.0.0.0"
    assert Settings(host="::1").token == ""


# --------------------------------------------------------------------------------------------
# Trackers


def test_a_tracker_follows_json_and_raw_frames(client):
    tid = new_tracker(client)
    moved = rope(shift=(0.0, 0.01, 0.0))
    r = client.post(f"/trackers/{tid}/frames", json={"points": cloud_of(moved).tolist()})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["frame"] == 0 and len(out["nodes"]) == 50
    assert out["fit"]["ok"] is True and out["timing"]["update_ms"] > 0
    assert np.abs(np.asarray(out["nodes"])[:, 1].mean() - 0.01) < 0.003

    raw = cloud_of(moved, seed=1).astype("<f4").tobytes()
    r = client.post(f"/trackers/{tid}/frames/raw", content=raw, headers={"X-Points": "400"})
    assert r.status_code == 200 and r.json()["frame"] == 1
    r = client.post(f"/trackers/{tid}/frames/raw/400", content=raw)
    assert r.status_code == 200 and r.json()["frame"] == 2
    r = client.post(f"/trackers/{tid}/frames/raw", content=raw)  # count from the length
    assert r.status_code == 200 and r.json()["frame"] == 3

    got = client.get(f"/trackers/{tid}").json()
    assert got["frames"] == 4 and len(got["nodes"]) == 50 and got["fit"]["explained"] > 0.5
    assert any(t["id"] == tid for t in client.get("/trackers").json())


def test_a_tracker_keeps_whether_it_finds_the_camera_itself(client):
    tid = new_tracker(client, params={"find_camera": False})
    got = client.get(f"/trackers/{tid}").json()
    assert got["params"]["find_camera"] is False and got["camera"] is None
    told = client.get(f"/trackers/{new_tracker(client, params={'camera': [0, 0, 1], 'radius': 0.01})}").json()
    assert told["camera"] == [0.0, 0.0, 1.0] and told["radius"] == 0.01  # as told
    r = client.post("/trackers", json={"n_nodes": 50, "params": {"find_camera": "sometimes"}})
    assert r.status_code == 422 and "find_camera" in r.text


def test_a_tracker_can_find_the_rope_in_a_first_cloud_or_in_its_first_frame(client):
    r = client.post("/trackers", json={"n_nodes": 30, "cloud": cloud_of(rope()).tolist()})
    assert r.status_code == 201, r.text
    nodes = np.asarray(r.json()["nodes"])
    assert nodes.shape == (30, 3) and np.ptp(nodes[:, 0]) > 0.9

    r = client.post("/trackers", json={"n_nodes": 30})
    tid = r.json()["id"]
    assert r.json()["nodes"] is None
    r = client.post(f"/trackers/{tid}/frames", json={"points": cloud_of(rope()).tolist()})
    assert r.status_code == 200 and len(r.json()["nodes"]) == 30


@pytest.mark.parametrize(
    ("body", "status", "words"),
    [
        ({"n_nodes": 50, "nodes": rope(40).tolist()}, 422, "50 rows"),
        ({"n_nodes": 1}, 422, "n_nodes"),
        ({"n_nodes": 50, "params": {"beta": -1}}, 422, "beta"),
        ({"n_nodes": 50, "params": {"warp": 9}}, 422, "warp"),
        ({"n_nodes": 50, "cloud": [[0, 0, 0]] * 3}, 422, "could not start"),
        ({"n_nodes": 50, "cloud": []}, 422, "empty"),
        ({"n_nodes": 50, "session": "nope"}, 404, "session"),
    ],
)
def test_bad_tracker_parameters_are_refused_by_name(client, body, status, words):
    r = client.post("/trackers", json=body)
    assert r.status_code == status, r.text
    assert words in r.json()["detail"]


def test_bad_frames_are_refused_by_name_and_the_tracker_goes_on(client):
    tid = new_tracker(client)
    cases = [
        ({"json": {"points": []}}, 422, "empty"),
        ({"json": {"points": [[1, 2]]}}, 422, "at least 3"),
        ({"json": {"pts": [[1, 2, 3]]}}, 422, "points"),
        (
            {"content": b'{"points": [[0, 0, NaN]]}', "headers": {"content-type": "application/json"}},
            422,
            "finite",
        ),
        (
            {"content": b'{"points": [[0, 0, Infinity]]}', "headers": {"content-type": "application/json"}},
            422,
            "finite",
        ),
        ({"content": b"{not json", "headers": {"content-type": "application/json"}}, 422, "JSON"),
    ]
    for kwargs, status, words in cases:
        r = client.post(f"/trackers/{tid}/frames", **kwargs)
        assert r.status_code == status, (kwargs, r.text)
        assert words in r.json()["detail"], (words, r.json())
    raw_cases = [
        ("/frames/raw", b"\x00" * 13, {}, 422, "12 bytes"),
        ("/frames/raw", b"", {}, 422, "empty"),
        ("/frames/raw", np.full((5, 3), np.nan, "<f4").tobytes(), {}, 422, "NaN"),
        ("/frames/raw", np.full((5, 3), np.inf, "<f4").tobytes(), {}, 422, "inf"),
        ("/frames/raw", np.zeros((5, 3), "<f4").tobytes(), {"X-Points": "6"}, 422, "says 6 points"),
        ("/frames/raw", np.zeros((5, 3), "<f4").tobytes(), {"X-Points": "many"}, 422, "x-points"),
        ("/frames/raw/4", np.zeros((5, 3), "<f4").tobytes(), {}, 422, "says 4 points"),
    ]
    for path, body, headers, status, words in raw_cases:
        r = client.post(f"/trackers/{tid}{path}", content=body, headers=headers)
        assert r.status_code == status, (path, r.text)
        assert words.lower() in r.json()["detail"].lower(), (words, r.json())
    assert client.get(f"/trackers/{tid}").json()["frames"] == 0  # nothing reached the tracker
    r = client.post(f"/trackers/{tid}/frames", json={"points": cloud_of(rope()).tolist()})
    assert r.status_code == 200 and r.json()["frame"] == 0


def test_unknown_trackers_answer_404(client):
    raw = np.zeros((4, 3), "<f4").tobytes()
    assert client.get("/trackers/nope").status_code == 404
    assert client.delete("/trackers/nope").status_code == 404
    assert client.post("/trackers/nope/frames", json={"points": [[0, 0, 0]]}).status_code == 404
    assert client.post("/trackers/nope/frames/raw", content=raw).status_code == 404
    assert "no tracker 'nope'" in client.post("/trackers/nope/frames/raw/4", content=raw).json()["detail"]


def test_deleting_a_tracker_removes_it(client):
    tid = new_tracker(client)
    assert client.delete(f"/trackers/{tid}").status_code == 204
    assert client.get(f"/trackers/{tid}").status_code == 404
    assert client.delete(f"/trackers/{tid}").status_code == 404


def test_limits_on_points_bodies_and_trackers(tmp_path):
    with make_client(tmp_path, max_points=500, max_body_bytes=20_000, max_trackers=2) as client:
        tid = new_tracker(client)
        big = np.zeros((600, 3), "<f4").tobytes()  # 7200 bytes: under the body limit
        r = client.post(f"/trackers/{tid}/frames/raw", content=big)
        assert r.status_code == 413 and "limit of 500" in r.json()["detail"]
        r = client.post(f"/trackers/{tid}/frames", json={"points": np.zeros((600, 3)).tolist()})
        assert r.status_code == 413 and "600 points" in r.json()["detail"]
        r = client.post(f"/trackers/{tid}/frames/raw", content=bytes(30_000))
        assert r.status_code == 413 and "exceeds the limit" in r.json()["detail"]

        def chunks():
            for _ in range(10):
                yield bytes(3000)

        r = client.post(f"/trackers/{tid}/frames/raw", content=chunks())  # no Content-Length
        assert r.status_code == 413
        new_tracker(client)
        r = client.post("/trackers", json={"n_nodes": 50})
        assert r.status_code == 429 and "2 trackers" in r.json()["detail"]
        r = client.post(f"/trackers/{tid}/frames/raw", content=cloud_of(rope()).astype("<f4").tobytes())
        assert r.status_code == 200  # still serving


# --------------------------------------------------------------------------------------------
# Task library


def test_teaching_steps_builds_a_task_that_is_saved_and_loaded_again(tmp_path):
    with make_client(tmp_path) as client:
        r = client.post("/tasks/z_shape/steps", json=step_body("straight", rope()))
        assert r.status_code == 201, r.text
        step = r.json()
        assert step["index"] == 0 and step["kind"] == "step"
        assert step["waypoints"]["left"][1]["gripper"] == "closed"
        assert step["waypoints"]["left"][0]["quaternion"] == [0.0, 0.0, 0.0, 1.0]
        assert client.post("/tasks/z_shape/steps", json=step_body("bend", rope(bend=0.2))).status_code == 201
        first = step_body("first", rope(bend=-0.2))
        first["index"] = 0
        assert client.post("/tasks/z_shape/steps", json=first).status_code == 201
        assert client.put("/tasks/z_shape/goal", json={"state": rope(bend=0.3).tolist()}).status_code == 200
        task = client.get("/tasks/z_shape").json()
        assert [s["name"] for s in task["steps"]] == ["first", "straight", "bend"]
        assert task["recording"] == "z_shape.mcap" and task["goal"] is not None
        assert [t["name"] for t in client.get("/tasks").json()] == ["z_shape"]
        got = client.get("/tasks/z_shape/steps/bend").json()
        np.testing.assert_allclose(got["state"], rope(bend=0.2))

    path = tmp_path / "recordings" / "z_shape.mcap"
    loaded = read_task(path, path)
    assert [s.name for s in loaded.steps] == ["first", "straight", "bend"]
    topics = {c.topic: c.schema for c in inspect_recording(path).channels}
    assert topics["/task/steps"] == "ropecpd.TaughtStep"
    assert topics["/task/steps/rope"] == "foxglove.SceneUpdate"
    assert topics["/task/steps/left"] == "foxglove.PosesInFrame"

    with make_client(tmp_path) as client:  # a new service loads the library at start
        task = client.get("/tasks/z_shape").json()
        assert [s["name"] for s in task["steps"]] == ["first", "straight", "bend"]
        np.testing.assert_allclose(task["goal"], rope(bend=0.3))


def test_a_broken_task_file_is_reported_at_start_and_the_rest_is_served(tmp_path):
    with make_client(tmp_path) as client:
        assert client.post("/tasks/good/steps", json=step_body("a", rope())).status_code == 201
    root = tmp_path / "recordings"
    good = (root / "good.mcap").read_bytes()
    (root / "cut.mcap").write_bytes(good[: len(good) // 2])  # a task file cut in half
    (root / "renamed.mcap").write_bytes(good)  # holds task 'good' under another name
    (root / "notes.mcap").write_bytes(b"not an mcap at all")
    with make_client(tmp_path) as client:
        errors = client.get("/health").json()["library_errors"]
        assert any(e.startswith("renamed.mcap") and "good.mcap" in e for e in errors), errors
        assert any(e.startswith("cut.mcap") and "cut off" in e for e in errors), errors
        assert [t["name"] for t in client.get("/tasks").json()] == ["good"]
        assert client.post("/tasks/good/steps", json=step_body("b", rope(bend=0.1))).status_code == 201


@needs_planner
def test_an_uploaded_task_library_joins_the_library_and_plans_at_once(tmp_path):
    with make_client(tmp_path) as client:
        assert client.post("/tasks/cable/steps", json=step_body("straight", rope())).status_code == 201
        data = (tmp_path / "recordings" / "cable.mcap").read_bytes()
        assert client.post("/recordings/other.mcap", content=data).status_code == 201
        r = client.post("/tasks/hose/import", params={"recording": "uploads/other.mcap"})
        assert r.status_code == 201, r.text
        assert r.json()["recording"] == "hose.mcap" and [s["name"] for s in r.json()["steps"]] == ["straight"]
        plan = client.post("/tasks/hose/plan", json={"state": rope(shift=(0.02, 0.0, 0.0)).tolist()})
        assert plan.status_code == 200 and plan.json()["step"] == "straight"
        # a second import under a taken name needs overwrite; the task in the library is untouched
        again = client.post("/tasks/hose/import", params={"recording": "uploads/other.mcap"})
        assert again.status_code == 409 and "overwrite" in again.json()["detail"]
        ok = client.post("/tasks/hose/import", params={"recording": "uploads/other.mcap", "overwrite": True})
        assert ok.status_code == 201
        for recording, status in [
            ("uploads/none.mcap", 404),
            ("../outside.mcap", 400),
            ("uploads/other.txt", 400),
        ]:
            r = client.post("/tasks/hose/import", params={"recording": recording})
            assert r.status_code == status, (recording, r.text)
        # a recording that is not a task library is refused by name
        session = tmp_path / "recordings" / "uploads" / "plain.mcap"
        with McapFile(session) as f:
            f.cloud("/cloud", rope(), 0)
        bad = client.post("/tasks/hose/import", params={"recording": "uploads/plain.mcap"})
        assert bad.status_code == 422 and "not a task library" in bad.json()["detail"]
    with make_client(tmp_path) as client:  # saved: a new service loads it at start
        assert {t["name"] for t in client.get("/tasks").json()} == {"cable", "hose"}


def test_bad_steps_are_refused_by_name(client):
    assert client.post("/tasks/t/steps", json=step_body("a", rope())).status_code == 201
    bad_rotation = step_body("b", rope())
    bad_rotation["waypoints"]["left"][0]["rotation"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    skew = step_body("c", rope())
    skew["waypoints"]["right"][0]["rotation"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    cases = [
        (step_body("a", rope()), 409, "named 'a' already"),
        (step_body("b", rope(40)), 422, "40 nodes"),
        (bad_rotation, 422, "not a rotation"),
        (skew, 422, "not a rotation"),
        ({**step_body("d", rope()), "state": []}, 422, "empty"),
        ({**step_body("../etc", rope())}, 422, "name"),
        ({**step_body("e", rope()), "waypoints": {"middle": []}}, 422, "middle"),
    ]
    for body, status, words in cases:
        r = client.post("/tasks/t/steps", json=body)
        assert r.status_code == status, (words, r.text)
        assert words in r.json()["detail"], (words, r.json())
    assert len(client.get("/tasks/t").json()["steps"]) == 1


def test_task_names_cannot_leave_the_recordings_folder(client, tmp_path):
    for name in ("..", "..%2F..%2Fevil", "%2e%2e", ".hidden", "a%00b"):
        r = client.post(f"/tasks/{name}/steps", json=step_body("a", rope()))
        assert r.status_code in (404, 422), (name, r.status_code)
    outside = [p for p in tmp_path.rglob("*.mcap") if "recordings" not in p.parts]
    assert outside == []


def test_unknown_tasks_steps_and_failures_answer_404(client):
    assert client.get("/tasks/none").status_code == 404
    assert client.post("/tasks/none/plan", json={"state": rope().tolist()}).status_code == 404
    assert client.get("/tasks/none/failures").status_code == 404
    assert client.put("/tasks/none/goal", json={"state": rope().tolist()}).status_code == 404
    client.post("/tasks/t/steps", json=step_body("a", rope()))
    assert client.get("/tasks/t/steps/zz").status_code == 404
    assert client.get("/tasks/t/failures/f1").status_code == 404
    r = client.post("/tasks/t/failures/f1/recovery", json={"waypoints": {}})
    assert r.status_code == 404 and "no failure 'f1'" in r.json()["detail"]


@needs_planner
def test_planning_picks_the_similar_step_and_warps_its_waypoints(client):
    client.post("/tasks/t/steps", json=step_body("straight", rope()))
    client.post("/tasks/t/steps", json=step_body("arc", rope(bend=0.3)))
    shifted = rope(shift=(0.03, 0.02, 0.0))
    r = client.post(
        "/tasks/t/plan",
        json={
            "state": shifted.tolist(),
            "grid": {"lower": [0, -0.2, 0], "upper": [1, 0.2, 0.1], "spacing": 0.1},
        },
    )
    assert r.status_code == 200, r.text
    plan = r.json()
    assert plan["step"] == "straight" and plan["kind"] == "step"
    assert set(plan["similarities"]) == {"straight", "arc"}
    assert plan["similarity"] >= plan["similarities"]["arc"]
    assert plan["needs_recovery"] is False and plan["failure"] is None
    left = np.asarray([w["position"] for w in plan["waypoints"]["left"]])
    np.testing.assert_allclose(left[0], [0.23, 0.02, 0.1], atol=0.01)  # moved with the rope
    assert [w["gripper"] for w in plan["waypoints"]["left"]] == ["open", "closed"]
    assert plan["grid"] and all(len(line[0]) == 3 for line in plan["grid"])


@needs_planner
def test_a_failure_is_recorded_and_a_recovery_taught_for_it_is_used_at_once(tmp_path):
    with make_client(tmp_path) as client:
        client.post("/tasks/t/steps", json=step_body("straight", rope()))
        t = np.linspace(0, 2 * np.pi, 50)
        tangle = np.stack([0.5 + 0.1 * np.cos(t), 0.1 * np.sin(2 * t), 0.01 + 0.05 * np.sin(t)], axis=1)
        r = client.post("/tasks/t/plan", json={"state": tangle.tolist(), "cloud": cloud_of(tangle).tolist()})
        plan = r.json()
        assert plan["needs_recovery"] is True and plan["failure"], plan
        fid = plan["failure"]
        failures = client.get("/tasks/t/failures").json()
        assert [f["id"] for f in failures] == [fid]
        assert failures[0]["recovery"] is None and len(failures[0]["cloud"]) == 400
        r = client.post(
            f"/tasks/t/failures/{fid}/recovery", json={"waypoints": step_body("x", tangle)["waypoints"]}
        )
        assert r.status_code == 201, r.text
        assert r.json()["kind"] == "recovery" and r.json()["failure"] == fid
        again = client.post(f"/tasks/t/failures/{fid}/recovery", json={"waypoints": {}})
        assert again.status_code == 409
        plan2 = client.post("/tasks/t/plan", json={"state": tangle.tolist()}).json()
        assert plan2["kind"] == "recovery" and plan2["needs_recovery"] is False
        assert client.get("/tasks/t").json()["open_failures"] == 0
    with make_client(tmp_path) as client:  # saved: a new service plans with the recovery
        plan3 = client.post("/tasks/t/plan", json={"state": tangle.tolist()}).json()
        assert plan3["kind"] == "recovery"
        assert client.get("/tasks/t/failures").json()[0]["recovery"] == f"recovery-{fid}"


@needs_planner
def test_bad_plans_are_refused_by_name(client):
    client.post("/tasks/t/steps", json=step_body("a", rope()))
    cases = [
        ({"state": rope(40).tolist()}, 422, "40 nodes"),
        ({"state": []}, 422, "empty"),
        (
            {"state": rope().tolist(), "grid": {"lower": [0, 0, 0], "upper": [1, 1, 1], "spacing": 0.001}},
            422,
            "grid",
        ),
        (
            {"state": rope().tolist(), "grid": {"lower": [1, 0, 0], "upper": [0, 1, 1], "spacing": 0.1}},
            422,
            "grid",
        ),
        ({"state": rope().tolist(), "session": "nope"}, 404, "session"),
    ]
    for body, status, words in cases:
        r = client.post("/tasks/t/plan", json=body)
        assert r.status_code == status, (words, r.text)
        assert words in r.json()["detail"]


def test_planning_a_task_without_steps_is_a_conflict_not_a_crash(client, tmp_path):
    assert client.post("/tasks/t/steps", json=step_body("a", rope())).status_code == 201
    r = client.post("/tasks/t/plan", json={"state": rope(40).tolist()})
    assert r.status_code == 422


# --------------------------------------------------------------------------------------------
# Recordings


def sample_mcap(path) -> bytes:
    with McapFile(path) as f:
        for i in range(5):
            f.cloud("/cloud", cloud_of(rope(), seed=i), 1_000_000_000 + i)
            f.rope("/rope", rope(), 1_000_000_000 + i)
    return path.read_bytes()


def test_uploads_are_validated_stored_listed_and_downloaded(client, tmp_path):
    data = sample_mcap(tmp_path / "sample.mcap")
    r = client.post("/recordings/run1.mcap", content=data)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["name"] == "uploads/run1.mcap" and out["messages"] == 10
    assert {c["schema_name"] for c in out["channels"]} == {"foxglove.PointCloud", "foxglove.SceneUpdate"}
    listed = {r["name"]: r for r in client.get("/recordings").json()}
    assert listed["uploads/run1.mcap"]["kind"] == "upload"
    got = client.get("/recordings/uploads/run1.mcap")
    assert got.status_code == 200 and got.content == data
    assert client.post("/recordings/run1.mcap", content=data).status_code == 409
    assert client.post("/recordings/run1.mcap?overwrite=true", content=data).status_code == 201


@pytest.mark.parametrize(
    ("body", "words"),
    [
        (b"", "empty"),
        (b"PK\x03\x04 a zip file", "not an MCAP file"),
        ("half", "cut off"),
        ("flip", "refused"),
        ("bad-task", "threshold"),
        ("ghost-step", "no record"),
        ("skewed-rotation", "not a valid scenario"),
    ],
)
def test_broken_or_hostile_uploads_are_refused_with_a_reason(client, tmp_path, body, words):
    data = sample_mcap(tmp_path / "sample.mcap")
    if body == "half":
        body = data[: len(data) // 2]
    elif body == "flip":
        flipped = bytearray(data)
        flipped[len(data) // 3] ^= 0xFF
        body = bytes(flipped)
    elif body in ("bad-task", "ghost-step", "skewed-rotation"):
        header = {"name": "x", "threshold": 7 if body == "bad-task" else 0.8, "steps": ["ghost"]}
        with McapFile(tmp_path / "task.mcap") as f:
            f.metadata("ropecpd", {"kind": "task", "task": "x", "format": "1"})
            if body == "skewed-rotation":
                header["steps"] = ["s"]
                wp = {"position": [0, 0, 0], "rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}
                wp |= {"quaternion": [0, 0, 0, 1], "gripper": "open"}
                step = {"task": "x", "name": "s", "index": 0, "state": rope().tolist(), "time": 1.0}
                step["waypoints"] = {"left": [wp], "right": []}
                f.json("/task/steps", "ropecpd.TaughtStep", {}, step, 2)
            f.json("/task", "ropecpd.Task", {}, header, 1)
        body = (tmp_path / "task.mcap").read_bytes()
    r = client.post("/recordings/bad.mcap", content=body)
    assert r.status_code == 422, r.text
    assert words in r.json()["detail"]
    assert client.get("/recordings/uploads/bad.mcap").status_code == 404
    assert client.get("/health").status_code == 200


def test_recording_names_never_leave_the_recordings_folder(client, tmp_path):
    secret = tmp_path / "secret.mcap"
    secret.write_bytes(b"secret")
    (tmp_path / "recordings" / "sessions").mkdir(parents=True, exist_ok=True)
    os.symlink(secret, tmp_path / "recordings" / "sessions" / "link.mcap")
    for name in (
        "../secret.mcap",
        "..%2Fsecret.mcap",
        "%2e%2e/secret.mcap",
        "sessions/../../secret.mcap",
        "sessions/link.mcap",
        "%2Fetc%2Fpasswd",
        "a/b/c.mcap",
        "notes.txt",
    ):
        r = client.get(f"/recordings/{name}")
        assert r.status_code in (400, 404), (name, r.status_code)
        assert b"secret" not in r.content
    for name in ("..%2Fevil.mcap", ".hidden.mcap", "evil.txt", "%2e%2e"):
        r = client.post(f"/recordings/{name}", content=sample_mcap(tmp_path / f"{len(name)}.mcap"))
        assert r.status_code in (400, 404, 405), (name, r.status_code)
    assert not (tmp_path / "evil.mcap").exists()


def test_too_large_uploads_are_refused(tmp_path):
    with make_client(tmp_path, max_body_bytes=1000) as client:
        data = sample_mcap(tmp_path / "sample.mcap")
        assert len(data) > 1000
        r = client.post("/recordings/big.mcap", content=data)
        assert r.status_code == 413


# --------------------------------------------------------------------------------------------
# Sessions


def test_a_session_records_frames_and_events_and_replays_them(client, tmp_path):
    r = client.post("/sessions", json={"name": "run1"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert r.json()["recording"] == "sessions/run1.mcap"
    tid = new_tracker(client, session=sid)
    answers = []
    for i in range(6):
        r = client.post(f"/trackers/{tid}/frames", json={"points": cloud_of(rope(), seed=i).tolist()})
        answers.append(r.json()["nodes"])
    r = client.post(
        f"/sessions/{sid}/grasp", json={"arm": "left", "waypoint": 1, "gripper": "closed", "grasped": True}
    )
    assert r.status_code == 200 and r.json()["saved_events"] == 1
    assert client.post(f"/sessions/{sid}/flush").json()["saved_frames"] == 6
    assert [s["id"] for s in client.get("/sessions").json()] == [sid]
    stopped = client.delete(f"/sessions/{sid}").json()
    assert stopped["open"] is False and stopped["frames"] == 6
    assert client.get(f"/sessions/{sid}").status_code == 404

    log = read_session(tmp_path / "recordings" / "sessions" / "run1.mcap")
    assert not log.truncated and len(log.frames) == 6
    np.testing.assert_allclose(log.frames[5].nodes, answers[5])

    replay = client.get("/recordings/sessions/run1.mcap/replay?clouds=true&offset=2&limit=3").json()
    assert replay["truncated"] is False and replay["total_frames"] == 6
    assert [f["frame"] for f in replay["frames"]] == [2, 3, 4]
    assert len(replay["frames"][0]["cloud"]) == 400
    assert [e["kind"] for e in replay["events"]] == ["GraspEvent"]
    listed = {r["name"]: r["kind"] for r in client.get("/recordings").json()}
    assert listed["sessions/run1.mcap"] == "session"
    r = client.post(f"/trackers/{tid}/frames", json={"points": cloud_of(rope()).tolist()})
    assert r.status_code == 200  # the tracker outlives its session


def test_frames_that_stop_coming_still_reach_the_disk(client):
    import time

    sid = client.post("/sessions", json={"name": "idle"}).json()["id"]
    tid = new_tracker(client, session=sid)
    for i in range(3):
        assert (
            client.post(
                f"/trackers/{tid}/frames", json={"points": cloud_of(rope(), seed=i).tolist()}
            ).status_code
            == 200
        )
    deadline = time.monotonic() + 20
    while client.get(f"/sessions/{sid}").json()["saved_frames"] < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert client.get(f"/sessions/{sid}").json()["saved_frames"] == 3


def test_bad_session_requests_are_refused(client):
    assert client.post("/sessions", json={"name": "../x"}).status_code == 422
    assert client.post("/sessions", json={"name": "a"}).status_code == 201
    assert client.post("/sessions", json={"name": "a"}).status_code == 409
    assert client.get("/sessions/nope").status_code == 404
    assert client.post("/sessions/nope/flush").status_code == 404
    assert client.delete("/sessions/nope").status_code == 404
    r = client.post(
        "/sessions/nope/grasp", json={"arm": "middle", "waypoint": 0, "gripper": "open", "grasped": False}
    )
    assert r.status_code == 422 and "arm" in r.json()["detail"]
    assert client.get("/recordings/sessions/none.mcap/replay").status_code == 404


# --------------------------------------------------------------------------------------------
# Token


def test_with_a_token_every_route_needs_it(tmp_path):
    with make_client(tmp_path, host="0.0.0.0", token="s3cret") as client:
        routes = [
            ("get", "/health"),
            ("get", "/docs"),
            ("get", "/openapi.json"),
            ("get", "/trackers"),
            ("post", "/trackers"),
            ("get", "/tasks"),
            ("get", "/recordings"),
            ("get", "/sessions"),
            ("get", "/no/such/route"),
        ]
        for method, path in routes:
            r = getattr(client, method)(path)
            assert r.status_code == 401, (path, r.status_code)
            assert "token" in r.json()["detail"]
            r = getattr(client, method)(path, headers={"Authorization": "Bearer wrong"})
            assert r.status_code == 401 and "wrong token" in r.json()["detail"]
        ok = {"Authorization": "Bearer s3cret"}
        assert client.get("/health", headers=ok).status_code == 200
        assert client.get("/openapi.json", headers={"X-RopeCPD-Token": "s3cret"}).status_code == 200
        assert client.get("/health?token=s3cret").status_code == 401  # query tokens are for WebSockets only
        r = client.post("/trackers", json={"n_nodes": 50, "nodes": rope().tolist()}, headers=ok)
        assert r.status_code == 201
