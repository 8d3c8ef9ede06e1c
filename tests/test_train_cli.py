"""The train.py dispatcher: user mistakes end in one `error:` line and exit code 2."""

from __future__ import annotations

from pathlib import Path

import pytest

import train

REPO = Path(__file__).resolve().parents[1]


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    return err[0]


def test_unknown_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert train.main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in _one_error_line(capsys)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--noise", "loud"], "invalid choice 'loud' for argument '--noise'"),
        (["--bogus-flag"], "--bogus-flag"),
        (["--n-pairs", "abc"], "--n-pairs"),
        (["likelihood", "--folds"], "--folds"),
    ],
)
def test_bad_flags_give_one_line(argv: list[str], expected: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert train.main(argv) == 2
    assert expected in _one_error_line(capsys)


def test_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        train.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in train.COMMANDS:
        assert f"  {name} " in out


@pytest.mark.parametrize("name", sorted(train.COMMANDS))
def test_every_command_has_help(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        train.main([name, "--help"])
    assert exc.value.code == 0
    assert "--help" in capsys.readouterr().out


def test_a_reader_that_goes_away_gives_no_traceback() -> None:
    """``python train.py online --help | head -1``: the pipe closes before the help is written (here it is
    closed before the interpreter has started), which must end quietly, not in a BrokenPipeError trace."""
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, str(REPO / "train.py"), "online", "--help"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    assert proc.stdout is not None
    proc.stdout.close()  # the reader is gone before anything was written
    _, err = proc.communicate(timeout=120)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
