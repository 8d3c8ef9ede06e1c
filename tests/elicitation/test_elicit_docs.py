"""The code in docs/elicitation.md that prints output runs and prints what the page says: the Python
pilot example, and each `$ python train.py …` line of its console blocks."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import train

DOC = Path(__file__).resolve().parents[2] / "docs" / "elicitation.md"


def _python_example(text: str) -> tuple[str, str]:
    m = re.search(r"```python\n(.*?)```\n\nprints\n\n```\n(.*?)```", text, re.S)
    assert m, "docs/elicitation.md lost its Python example and its output"
    return m.group(1), m.group(2)


def _console_commands(text: str) -> list[tuple[list[str], str]]:
    out = []
    for block in re.findall(r"```console\n(.*?)```", text, re.S):
        for cmd in re.split(r"^\$ ", block, flags=re.M)[1:]:
            first, _, expected = cmd.partition("\n")
            argv = shlex.split(first)
            assert argv[:2] == ["python", "train.py"], first
            out.append((argv[2:], expected))
    return out


def test_the_documented_examples_print_what_the_page_says(tmp_path, monkeypatch, capsys):
    text = DOC.read_text()
    monkeypatch.chdir(tmp_path)
    code, expected = _python_example(text)
    exec(compile(code, str(DOC), "exec"), {"__name__": "docs_example"})
    assert capsys.readouterr().out == expected
    commands = _console_commands(text)
    assert len(commands) >= 2
    for argv, expected in commands:
        assert train.main(argv) == 0, argv
        assert capsys.readouterr().out == expected, argv
