"""The example on docs/rollouts.md runs and prints what the page says it prints."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "rollouts.md"


def test_rollouts_example_prints_what_the_page_shows(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    text = DOC.read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S)
    shown = re.search(r"It prints.*?```text\n(.*?)```", text, re.S)
    assert code is not None and shown is not None, "docs/rollouts.md lost its example or its output"
    monkeypatch.chdir(tmp_path)  # the example writes prefs.npz
    exec(compile(code.group(1), str(DOC), "exec"), {"__name__": "docs_rollouts"})
    assert capsys.readouterr().out == shown.group(1)
