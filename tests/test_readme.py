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


def _section(title: str) -> str:
    text = README.read_text()
    return text[text.index(f"## {title}") :].split("\n## ", 1)[0]


def test_the_two_commands_do_what_the_readme_says():
    block = re.search(r"```sh\n(.*?)```", _section("Two commands"), flags=re.S).group(1)
    targets = re.findall(r"^make (\w+)", block, flags=re.M)
    assert targets == ["run", "test"]
    dry = {
        t: subprocess.run(["make", "-n", t], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        for t in targets
    }
    assert dry["run"].strip().splitlines()[-1] == ".venv/bin/ropecpd console"  # starts the console
    test = dry["test"].strip().splitlines()
    assert any(" -m pytest" in line for line in test)  # the whole suite, after ruff
    assert [line.split()[1:3] for line in test if "ruff" in line] == [
        ["check", "ropecpd"],
        ["format", "--check"],
    ]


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
