"""Every Python snippet README.md shows runs as written (each block in a fresh namespace, in
order, from the repository root)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def test_readme_has_snippets():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_snippet_runs(i, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    namespace = {"__name__": f"readme_{i}"}
    exec(compile(BLOCKS[i], f"README.md block {i}", "exec"), namespace)
