"""Schemathesis against /openapi.json: generated requests (valid and invalid) never get a 5xx.

Every operation gets ``EXAMPLES`` generated cases; the last test checks that at least 500 ran.
The library holds one task with one step, and a tracker exists, so generated ids sometimes hit.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from server.app import create_app
from server.settings import Settings

EXAMPLES = 25
MIN_CASES = 500

_dir = Path(tempfile.mkdtemp(prefix="ropecpd-schemathesis-"))
app = create_app(Settings(recordings_dir=_dir / "recordings", max_points=2000, max_trackers=10_000))
_t = np.linspace(0.0, 1.0, 50)
_rope = np.stack([_t, 0 * _t, np.full(50, 0.01)], axis=1).tolist()
with TestClient(app) as _c:
    _c.post("/tasks/t/steps", json={"name": "s", "state": _rope, "waypoints": {"left": [], "right": []}})

schema = schemathesis.openapi.from_asgi("/openapi.json", app)
calls: list[tuple[str, int]] = []


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)
def test_no_generated_request_gets_a_server_error(case):
    response = case.call()
    calls.append((case.operation.label, response.status_code))
    case.validate_response(response, checks=[not_a_server_error])
    assert response.status_code < 500, (case.operation.label, response.status_code, response.text[:300])


def test_at_least_500_generated_cases_ran():
    if not calls:
        pytest.skip("run together with the generated cases")
    ran = {label for label, _ in calls}
    every = {f"{m.upper()} {p}" for p, ops in app.openapi()["paths"].items() for m in ops}
    if ran < every:  # pytest-xdist ran some operations' cases in another process: not counted here
        pytest.skip(f"the cases of {len(every - ran)} of {len(every)} operations ran in another process")
    assert len(calls) >= MIN_CASES, len(calls)
    assert all(status < 500 for _, status in calls)
    assert any(status < 300 for _, status in calls)  # some generated requests were accepted
    assert any(400 <= status < 500 for _, status in calls)  # and some refused


def teardown_module() -> None:
    import shutil
    from collections import Counter

    print(f"\nschemathesis: {len(calls)} cases", dict(Counter(s for _, s in calls)))
    shutil.rmtree(_dir, ignore_errors=True)
