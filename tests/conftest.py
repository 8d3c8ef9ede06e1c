"""Fixtures shared by the command tests."""

from __future__ import annotations

import signal

import pytest

import train


def pytest_configure(config: pytest.Config) -> None:
    """A test session started as a background job of a script (``cmd &``) inherits SIGINT *ignored*;
    its children inherit that, and Python installs no KeyboardInterrupt handler where SIGINT is ignored
    at start-up, so the Ctrl-C tests (``train.py`` runs, the study server) would test the shell that
    started pytest instead of the CLI. Restore the default handling here (in every xdist worker too)."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="module")
def quick_run(request, tmp_path_factory):
    """``(exit code, run folder)`` of ``train.main([*QUICK, "--out", folder])`` once per test module.

    ``QUICK`` is the module's command line, e.g. ``["absorbing", "--quick", "--backend", "serial"]``.
    A module can define its own ``quick_run`` instead (a local fixture overrides this one).
    """
    command = request.module.QUICK
    out = tmp_path_factory.mktemp(command[0]) / "run"
    return train.main([*command, "--out", str(out)]), out
