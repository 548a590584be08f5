"""The pages a user reads: the pandas walk-through runs as written, on real smoke data."""

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
pytestmark = pytest.mark.slow


def test_every_snippet_of_the_inspect_page_runs(project, monkeypatch):
    text = (ROOT / "docs" / "inspect.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(project)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "docs/inspect.md", "exec"), namespace)
    assert namespace["steps"]["concept_lead"].notna().all()
    assert len(namespace["flight"]) > 0 and os.path.getsize(project / "flight.png") > 10_000
