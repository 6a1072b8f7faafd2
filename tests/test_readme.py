"""The README's examples run as written."""

from __future__ import annotations

import importlib
import re
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_readme_register_example_runs_and_prints():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    res = namespace["res"]
    assert res.points.shape == (50, 3) and res.sigma2 > 0


def test_the_two_commands_set_up_and_then_run_the_console_and_the_tests():
    """``make run`` and ``make test`` (the README's two commands) create the venv, install, then
    start the console / run ruff and pytest: what make would do, read without doing it."""
    root = README.parent
    for target, runs in (
        ("run", ["ropecpd console"]),
        ("test", ["ruff check", "ruff format --check", "pytest"]),
    ):
        plan = subprocess.run(
            ["make", "-n", "-B", target], cwd=root, capture_output=True, text=True, timeout=60
        ).stdout
        assert "-m venv" in plan and "pip install" in plan, plan
        for command in runs:
            assert command in plan, f"make {target} does not run {command!r}:\n{plan}"


def test_readme_tracking_example_reads_the_radius_off_the_clouds_of_a_camera_it_is_told():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    script = next(b for b in blocks if "ropecpd.Tracker(" in b)
    namespace: dict = {}
    exec(compile(script, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    tracker = namespace["tracker"]
    assert tracker.quality.ok and abs(tracker.radius - 0.008) < 0.002
    # the nodes lie on the rope's axis (z = 0), not on the seen surface 6 mm above it
    assert abs(float(namespace["nodes"][:, 2].mean())) < 0.002


def test_readme_scripting_example_runs_a_whole_task_as_the_console_does(tmp_path, monkeypatch):
    """The scripting section's example, as written: a trial rope, the one task loop, the judge."""
    monkeypatch.setenv("ROPECPD_RECORDINGS", str(tmp_path))  # its session files go here
    shipped = README.parent / "recordings"
    for f in shipped.glob("*.mcap"):
        (tmp_path / f.name).write_bytes(f.read_bytes())
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    script = next(b for b in blocks if "new_trial" in b)
    namespace: dict = {}
    exec(compile(script, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    reports = namespace["reports"]
    assert [r.step for r in reports] == ["fold-left", "fold-right"]
    assert all(r.status == "done" for r in reports)


def _section(title: str) -> str:
    text = README.read_text()
    return text[text.index(f"## {title}") :].split("\n## ", 1)[0]


def test_the_console_command_takes_the_options_the_readme_gives(monkeypatch):
    """The console script (pyproject's ``ropecpd``) run with each option the README's console
    section shows, and its example value, starts the console with them."""
    from app.console import Console

    script = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]["ropecpd"]
    module, name = script.split(":")
    main = getattr(importlib.import_module(module), name)
    usage = re.search(r"ropecpd console((?: \[--[\w-]+ [^\]]+\])+)", _section("The console")).group(1)
    options = re.findall(r"\[(--[\w-]+) ([^\]]+)\]", usage)
    assert [o for o, _ in options] == ["--port", "--task"]
    asked: list[dict] = []

    def start(cls, **kw):  # where the console would start: note what it was asked, start nothing
        asked.append(kw)
        raise OSError("not started by this test")

    monkeypatch.setattr(Console, "start", classmethod(start))
    assert main(["console", *[x for pair in options for x in pair]]) == 2  # the refusal's exit code
    assert asked == [{"host": "127.0.0.1", "port": 8080, "task": "NAME"}]
