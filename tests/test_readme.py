"""The README's examples run as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_register_example_runs_and_prints():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    res = namespace["res"]
    assert res.points.shape == (50, 3) and res.sigma2 > 0


def test_readme_shows_both_commands():
    text = README.read_text()
    assert "make run" in text and "make test" in text
