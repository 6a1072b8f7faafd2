"""Renaming and deleting a recovery: the library's methods and their routes (REST)."""

from __future__ import annotations

import numpy as np
import pytest

from server.library import Library, LibraryError
from tests.test_server import make_client, rope, step_body


def _tangle() -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 50)
    return np.stack([0.5 + 0.1 * np.cos(t), 0.1 * np.sin(2 * t), 0.01 + 0.05 * np.sin(t)], axis=1)


def _with_recovery(client) -> str:
    """A task 't' with one step, one failure and the recovery taught for it; the failure's id."""
    client.post("/tasks/t/steps", json=step_body("straight", rope()))
    plan = client.post("/tasks/t/plan", json={"state": _tangle().tolist()}).json()
    fid = plan["failure"]
    r = client.post(
        f"/tasks/t/failures/{fid}/recovery",
        json={"name": "untangle", "waypoints": step_body("x", _tangle())["waypoints"]},
    )
    assert r.status_code == 201, r.text
    return fid


def test_a_recovery_is_renamed_and_planned_under_its_new_name(tmp_path):
    with make_client(tmp_path) as client:
        fid = _with_recovery(client)
        assert client.get("/tasks/t/recoveries/untangle").json()["failure"] == fid
        r = client.patch("/tasks/t/recoveries/untangle", json={"name": "loosen"})
        assert r.status_code == 200, r.text
        assert r.json()["name"] == "loosen" and r.json()["kind"] == "recovery"
        assert client.get(f"/tasks/t/failures/{fid}").json()["recovery"] == "loosen"
        assert client.post("/tasks/t/plan", json={"state": _tangle().tolist()}).json()["step"] == "loosen"
        assert client.get("/tasks/t/recoveries/untangle").status_code == 404
        # refused: a name taken, a bad name, an unknown recovery; nothing changes
        assert client.patch("/tasks/t/recoveries/loosen", json={"name": "straight"}).status_code == 409
        assert client.patch("/tasks/t/recoveries/loosen", json={"name": "../x"}).status_code == 422
        assert client.patch("/tasks/t/recoveries/nope", json={"name": "y"}).status_code == 404
        assert client.patch("/tasks/nope/recoveries/loosen", json={"name": "y"}).status_code == 404
    with make_client(tmp_path) as client:  # saved
        assert client.get(f"/tasks/t/failures/{fid}").json()["recovery"] == "loosen"
        assert [s["name"] for s in client.get("/tasks/t").json()["recoveries"]] == ["loosen"]


def test_a_deleted_recovery_leaves_its_failure_open_for_another(tmp_path):
    with make_client(tmp_path) as client:
        fid = _with_recovery(client)
        assert client.delete("/tasks/t/recoveries/untangle").status_code == 204
        assert client.delete("/tasks/t/recoveries/untangle").status_code == 404
        task = client.get("/tasks/t").json()
        assert task["recoveries"] == [] and task["open_failures"] == 1
        assert client.get(f"/tasks/t/failures/{fid}").json()["recovery"] is None
        plan = client.post(
            "/tasks/t/plan", json={"state": _tangle().tolist(), "record_failure": False}
        ).json()
        assert plan["step"] == "straight" and plan["needs_recovery"] is True
    with make_client(tmp_path) as client:  # saved: still gone, and a new recovery can be taught
        assert client.get("/tasks/t").json()["recoveries"] == []
        r = client.post(
            f"/tasks/t/failures/{fid}/recovery", json={"waypoints": step_body("x", _tangle())["waypoints"]}
        )
        assert r.status_code == 201, r.text


def test_library_methods_refuse_with_the_status_that_fits(tmp_path):
    lib = Library(tmp_path).load()
    lib.teach_step("t", "straight", rope(), {}, None)
    with pytest.raises(LibraryError) as e:
        lib.delete_recovery("t", "nope")
    assert e.value.status == 404
    with pytest.raises(LibraryError) as e:
        lib.rename_recovery("t", "nope", "other")
    assert e.value.status == 404
    with pytest.raises(ValueError, match="not allowed"):
        lib.rename_recovery("t", "nope", "a/b")


def _halfway() -> np.ndarray:
    """A rope between the tangle and the straight step: where a first recovery move left it."""
    return 0.5 * (_tangle() + rope())


def test_a_recovery_of_several_moves_plans_each_from_its_own_start_and_survives_a_reload(tmp_path):
    with make_client(tmp_path) as client:
        fid = _with_recovery(client)
        wps = step_body("x", _halfway())["waypoints"]
        # a further move needs the state it starts from: from the failure's it would repeat move 1
        r = client.post(f"/tasks/t/failures/{fid}/recovery", json={"name": "smooth", "waypoints": wps})
        assert r.status_code == 409 and "state it starts from" in r.json()["detail"]
        r = client.post(
            f"/tasks/t/failures/{fid}/recovery", json={"waypoints": wps, "state": _halfway().tolist()}
        )
        assert r.status_code == 201, r.text
        second = r.json()["name"]
        assert second == f"recovery-{fid}-2" and r.json()["failure"] == fid
        failure = client.get(f"/tasks/t/failures/{fid}").json()
        assert failure["recovery"] == "untangle" and failure["recoveries"] == ["untangle", second]
        # the planner picks the move whose start fits the rope in front of it
        assert client.post("/tasks/t/plan", json={"state": _tangle().tolist()}).json()["step"] == "untangle"
        assert client.post("/tasks/t/plan", json={"state": _halfway().tolist()}).json()["step"] == second
        assert client.patch(f"/tasks/t/recoveries/{second}", json={"name": "smooth"}).status_code == 200
    with make_client(tmp_path) as client:  # saved, in order, with the new name
        assert client.get(f"/tasks/t/failures/{fid}").json()["recoveries"] == ["untangle", "smooth"]
        assert [s["name"] for s in client.get("/tasks/t").json()["recoveries"]] == ["untangle", "smooth"]
        assert client.get("/tasks/t/recoveries/smooth").json()["state"] == _halfway().tolist()
        # deleting the first move leaves the second; the failure is open only when none is left
        assert client.delete("/tasks/t/recoveries/untangle").status_code == 204
        task = client.get("/tasks/t").json()
        assert [s["name"] for s in task["recoveries"]] == ["smooth"] and task["open_failures"] == 0
        assert client.get(f"/tasks/t/failures/{fid}").json()["recovery"] == "smooth"
        assert client.delete("/tasks/t/recoveries/smooth").status_code == 204
        assert client.get("/tasks/t").json()["open_failures"] == 1


def test_a_failure_is_deleted_only_with_its_recoveries_when_it_has_some(tmp_path):
    with make_client(tmp_path) as client:
        fid = _with_recovery(client)
        r = client.delete(f"/tasks/t/failures/{fid}")
        assert r.status_code == 409 and "untangle" in r.json()["detail"]  # nothing deleted
        assert client.get(f"/tasks/t/failures/{fid}").status_code == 200
        assert client.delete(f"/tasks/t/failures/{fid}?recoveries=true").status_code == 204
        assert client.get(f"/tasks/t/failures/{fid}").status_code == 404
        assert client.get("/tasks/t").json()["recoveries"] == []
        assert client.post("/tasks/t/plan", json={"state": _tangle().tolist()}).json()["step"] == "straight"
        lone = client.post("/tasks/t/plan", json={"state": _tangle().tolist()}).json()["failure"]
        assert client.delete(f"/tasks/t/failures/{lone}").status_code == 204
        assert client.delete(f"/tasks/t/failures/{lone}").status_code == 404
        assert client.delete("/tasks/nope/failures/x").status_code == 404
    with make_client(tmp_path) as client:  # saved
        assert {f["id"] for f in client.get("/tasks/t/failures").json()}.isdisjoint({fid, lone})
