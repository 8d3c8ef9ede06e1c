"""Every ```python block in docs/ that is followed by an output block runs and prints exactly that.

A block's output block is the next fenced block without a language, after a line ``Output…:``. The
blocks run in a fresh namespace from the repository root, so the pages cannot drift from the code.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md"))
EXAMPLE = re.compile(r"```python\n(?P<code>.*?)```\s*\n+Output[^\n]*:\s*\n+```\n(?P<out>.*?)```", re.S)


def examples() -> list[tuple[str, str, str]]:
    found = []
    for page in DOCS:
        text = page.read_text()
        for m in EXAMPLE.finditer(text):
            line = text[: m.start()].count("\n") + 1
            found.append((f"{page.name}:{line}", m.group("code"), m.group("out")))
    return found


def test_the_pages_have_examples_with_outputs() -> None:
    names = {name.split(":")[0] for name, _, _ in examples()}
    assert {"index.md", "models.md", "behaviour.md"} <= names


@pytest.mark.parametrize(("where", "code", "expected"), examples(), ids=[e[0] for e in examples()])
def test_doc_example_prints_its_output_block(
    where: str, code: str, expected: str, monkeypatch, tmp_path
) -> None:
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        exec(compile(code, where, "exec"), {"__name__": "__doc_example__"})
    printed = "\n".join(line.rstrip() for line in buf.getvalue().splitlines())
    assert printed == "\n".join(line.rstrip() for line in expected.strip("\n").splitlines()), where
    assert os.getcwd() == str(ROOT)
