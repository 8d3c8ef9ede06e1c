"""Run folders protect themselves, and the commands' conventions.

* another command's ``--out`` is refused with one line, identical across commands, before any work;
* two runs on one folder: the second stops with a clear line, nothing of the first is corrupted;
* Ctrl-C: one ``interrupted: …`` line, exit 130, the finished cells kept; the rerun says it resumes
  and computes only the rest;
* ``--quick`` never overrides a flag given explicitly; ``likelihood`` has defaults; the console script.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import train
from rlhf.experiments.runner import RunFolderError, check_run_folder, lock_run_folder, run_folder

REPO = Path(__file__).resolve().parents[1]
HUMAN = REPO / ".." / "shared" / "data" / "human"

# Each command with flags that make it small; the run-folder checks come before any work.
COMMANDS: dict[str, list[str]] = {
    "main": ["--rl-steps", "0", "--sb3-algorithm", "none", "--n-pairs", "50"],
    "sweep": ["sweep", "--quick"],
    "absorbing": ["absorbing", "--quick"],
    "advantage-vs-reward": ["advantage-vs-reward", "--quick"],
    "shaping": ["shaping", "--quick"],
    "likelihood": ["likelihood", "--data", str(HUMAN)],
    "human": ["human", "--quick"],
}


def _one_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# --------------------------------------------------------------------------- --out checks


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_another_commands_folder_is_refused_before_any_work(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if name in ("likelihood", "human") and not HUMAN.is_dir():
        pytest.skip(f"needs the human data in {HUMAN}")
    other = "sweep" if name != "sweep" else "main"
    out = tmp_path / "run"
    out.mkdir()
    config = json.dumps({"command": other, "seed": 1})
    (out / "config.json").write_text(config)
    (out / "results.json").write_text('{"theirs": true}')
    assert train.main([*COMMANDS[name], "--out", str(out)]) == 2
    assert _one_error(capsys) == (
        f"error: --out {out}: is the run folder of `train.py {other}`; `train.py {name}` will not overwrite "
        "it (choose another --out, or remove that folder)"
    )
    assert (out / "config.json").read_text() == config
    assert (out / "results.json").read_text() == '{"theirs": true}'
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "results.json"]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_out_that_is_a_file_gives_the_same_line_everywhere(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if name in ("likelihood", "human") and not HUMAN.is_dir():
        pytest.skip(f"needs the human data in {HUMAN}")
    out = tmp_path / "file"
    out.write_text("x")
    assert train.main([*COMMANDS[name], "--out", str(out)]) == 2
    assert (
        _one_error(capsys)
        == f"error: --out {out}: exists and is not a directory; choose a folder for the run"
    )


def test_results_without_a_config_are_not_overwritten(tmp_path: Path) -> None:
    (tmp_path / "results.json").write_text("{}")
    with pytest.raises(RunFolderError, match=r"holds results but no config\.json"):
        check_run_folder(tmp_path, "sweep")
    (tmp_path / "config.json").write_text('{"x": 1}')
    with pytest.raises(RunFolderError, match="names no command"):
        check_run_folder(tmp_path, "sweep")
    (tmp_path / "config.json").write_text("[" * 10_000)
    with pytest.raises(RunFolderError, match="nested 10000 levels"):
        check_run_folder(tmp_path, "sweep")


def test_same_command_may_reuse_its_folder_and_config_records_the_command(tmp_path: Path) -> None:
    with run_folder(tmp_path / "r", "sweep") as folder:
        folder.write_config({"seed": 3, "command": "ignored"})
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    assert list(config) == ["command", "seed"] and config["command"] == "sweep"
    with run_folder(tmp_path / "r", "sweep"):
        pass
    with pytest.raises(RunFolderError, match=r"is the run folder of `train\.py sweep`"):
        with run_folder(tmp_path / "r", "human"):
            pass


# --------------------------------------------------------------------------- locks

HOLDER = """
import sys, time
from pathlib import Path
from rlhf.experiments.runner import run_folder
with run_folder(Path(sys.argv[1]), "sweep"):
    tmp = Path(sys.argv[1]) / "cells" / ".abc.json.123.tmp"
    tmp.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text("half-written")
    print("holding", flush=True)
    sys.stdin.readline()
"""


def test_a_second_process_on_one_folder_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A live run holds its folder: another run (a command, or run_cells directly) stops with one line and
    touches nothing — not even the first run's half-written temporary file."""
    from rlhf.experiments.runner import run_cells

    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "holding"
        assert train.main(["sweep", "--quick", "--out", str(out)]) == 2
        line = _one_error(capsys)
        assert line == (
            f"error: --out {out}: in use by another run (pid {holder.pid}, sweep); wait for it to finish or "
            "choose another --out"
        )
        with pytest.raises(RunFolderError, match=f"in use by another run \\(pid {holder.pid}, sweep\\)"):
            run_cells([{"x": 1}], _square, out, backend="serial", progress=False)
        assert (out / "cells" / ".abc.json.123.tmp").read_text() == "half-written"
        assert not list((out / "cells").glob("*.json"))
    finally:
        assert holder.stdin is not None
        holder.stdin.write("\n")
        holder.stdin.flush()
        holder.wait(timeout=60)
    # The lock dies with its holder: the folder is free again (and its stale temporary file is cleaned).
    assert run_cells([{"x": 3}], _square, out, backend="serial", progress=False) == [{"y": 9}]
    assert not list((out / "cells").glob(".*.tmp"))


def _square(cell: dict) -> dict:
    return {"y": cell["x"] ** 2}


def test_lock_is_reentrant_in_one_process(tmp_path: Path) -> None:
    with lock_run_folder(tmp_path, "a"):
        with lock_run_folder(tmp_path, "a"):
            pass
        probe = subprocess.run(
            [
                sys.executable,
                "-c",
                f"from rlhf.experiments.runner import check_run_folder; check_run_folder({str(tmp_path)!r}, 'a')",
            ],
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        assert probe.returncode == 1 and "in use by another run" in probe.stderr
    check_run_folder(tmp_path, "a")  # released


def test_two_commands_on_one_folder_at_once(tmp_path: Path) -> None:
    """Two real processes of one command on one folder: the second refuses, the first finishes intact."""
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "train.py"), "advantage-vs-reward", "--quick", "--backend", "serial",
           "--no-progress", "--out", str(out)]  # fmt: skip
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        _wait_for(lambda: (out / ".lock").is_file() and (out / ".lock").read_text(), first, 240)
        # Hold the first run inside its work (however fast it is) while the second starts.
        os.kill(first.pid, signal.SIGSTOP)
        try:
            second = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=240)
        finally:
            os.kill(first.pid, signal.SIGCONT)
        assert second.returncode == 2
        assert second.stderr.strip().splitlines() == [
            f"error: --out {out}: in use by another run (pid {first.pid}, advantage-vs-reward); wait for it to "
            "finish or choose another --out"
        ]
    finally:
        _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"] == "advantage-vs-reward" and len(results["per_mdp"]) == 6
    for path in (out / "cells").iterdir():
        assert not path.name.startswith("."), path
        assert json.loads(path.read_text())["cell"]["experiment"] == "advantage"


def _wait_for(cond, proc: subprocess.Popen, timeout: float) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        if proc.poll() is not None:
            pytest.fail(
                f"the run ended early with exit code {proc.returncode}: {proc.stderr.read() if proc.stderr else ''}"
            )
        time.sleep(0.02)
    pytest.fail("timed out waiting for the run")


# --------------------------------------------------------------------------- Ctrl-C and resume


def test_ctrl_c_then_resume(tmp_path: Path) -> None:
    """SIGINT to the whole process group (what a terminal's Ctrl-C does): one line, exit 130, finished
    cells kept; the same command again says it resumes and computes only the rest. The 10,000-pair cells
    keep the run busy for seconds after the first cell lands, so the signal finds work left to do."""
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "train.py"), "advantage-vs-reward", "--quick", "--sizes", "300", "1000",
           "3000", "10000", "--workers", "2", "--no-progress", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            start_new_session=True)  # fmt: skip
    cells = out / "cells"
    _wait_for(
        lambda: cells.is_dir() and any(p.suffix == ".json" and p.name[0] != "." for p in cells.iterdir()),
        proc,
        300,
    )
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    done = {p.name: p.read_bytes() for p in cells.glob("*.json")}
    assert proc.returncode == 130, err
    assert 1 <= len(done) < 12
    assert err.strip().splitlines() == [
        f"interrupted: {len(done)} of 12 cells done and kept in {out}; run the same command again to resume"
    ]
    assert not (out / "results.json").exists()
    # No worker (nor the resource tracker) outlives the interrupt.
    deadline = time.monotonic() + 30
    while _processes_in_session(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _processes_in_session(proc.pid)

    again = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert again.returncode == 0, again.stderr
    assert f"resuming: {len(done)} of 12 cells already done in {out}" in again.stderr.splitlines()
    assert "Traceback" not in again.stderr
    after = {p.name: p.read_bytes() for p in cells.glob("*.json")}
    assert len(after) == 12
    assert all(after[name] == data for name, data in done.items())  # kept, not recomputed
    assert len(json.loads((out / "results.json").read_text())["per_mdp"]) == 12


def _processes_in_session(sid: int) -> list[int]:
    """Live (non-zombie) processes whose session id is ``sid`` (Linux /proc; empty elsewhere)."""
    found = []
    for entry in Path("/proc").iterdir() if Path("/proc").is_dir() else []:
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] != "Z" and int(fields[3]) == sid:
            found.append(int(entry.name))
    return found


# --------------------------------------------------------------------------- --quick and defaults


def test_quick_keeps_explicit_flags() -> None:
    from rlhf_commands import shaping, sweep
    from rlhf_commands._advantage import resolve_advantage_run
    from rlhf_commands.absorbing import Args as AbsorbingArgs

    specs, sizes, _ = sweep._resolve(sweep.Args(quick=True, sizes=(300, 3000), n_mdps=2))
    assert sizes == (300, 3000) and len(specs) == 2
    specs, sizes, _ = sweep._resolve(sweep.Args(quick=True))
    assert sizes == sweep.QUICK_SIZES and len(specs) == sweep.QUICK_N_MDPS
    specs, sizes, _ = sweep._resolve(sweep.Args())
    assert sizes == sweep.DEFAULT_SIZES and len(specs) == 100

    args = AbsorbingArgs(quick=True, sizes=(500,), labels=("stochastic",), n_steps=7, n_mdps=2)
    specs, cells, _, config = resolve_advantage_run(
        args, "absorbing", (True,), quick_n_mdps=3, quick_sizes=(1000,), quick_n_steps=200
    )
    assert len(specs) == 2 and {c["size"] for c in cells} == {500}
    assert {c["labels"] for c in cells} == {"stochastic"} and {c["learner"]["n_steps"] for c in cells} == {7}
    specs, cells, _, _ = resolve_advantage_run(
        AbsorbingArgs(quick=True),
        "absorbing",
        (True,),
        quick_n_mdps=3,
        quick_sizes=(1000,),
        quick_n_steps=200,
    )
    assert (
        len(specs) == 3
        and {c["size"] for c in cells} == {1000}
        and {c["labels"] for c in cells} == {"noiseless"}
    )

    specs, cells, _, config = shaping._resolve(
        shaping.Args(quick=True, total_timesteps=600, eval_freq=300, size=50, n_mdps=1)
    )
    assert len(specs) == 1
    assert {(c["total_timesteps"], c["eval_freq"]) for c in cells} == {(600, 300)}
    assert config["resolved"]["size"] == 50
    _, cells, _, config = shaping._resolve(shaping.Args(quick=True))
    assert {(c["total_timesteps"], c["eval_freq"]) for c in cells} == {(4000, 200)}
    assert config["resolved"]["qlearning"] is None
    # the authors' protocol: config.json records what its cells use (Â* from 100 000 pairs, episodes)
    _, cells, _, config = shaping._resolve(shaping.Args(n_mdps=1, protocol="authors"))
    assert {c["advantage"]["size"] for c in cells if c.get("advantage")} == {100_000}
    assert config["resolved"]["size"] == 100_000 and config["resolved"]["total_timesteps"] is None
    assert config["resolved"]["qlearning"]["budget_unit"] == "episodes"


@pytest.mark.skipif(not HUMAN.is_dir(), reason=f"needs the human data in {HUMAN}")
def test_quick_keeps_explicit_flags_human() -> None:
    from rlhf_commands import human

    _, _, partitions, seeds, _ = human._resolve(human.Args(quick=True, partitions=(3,), seeds=(4, 5)))
    assert partitions == (3,) and seeds == (4, 5)
    _, _, partitions, seeds, _ = human._resolve(human.Args(quick=True))
    assert partitions == human.QUICK_PARTITIONS and seeds == (0,)


@pytest.mark.skipif(not HUMAN.is_dir(), reason=f"needs the human data in {HUMAN}")
def test_likelihood_defaults(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`likelihood` with no --data / --out reads the published human data and writes runs/likelihood/."""
    monkeypatch.chdir(tmp_path)
    assert train.main(["likelihood", "--folds", "2"]) == 0
    results = json.loads((tmp_path / "runs" / "likelihood" / "results.json").read_text())
    assert {"Regret-Privileged", "Pr-Privileged"} <= set(results["conditions"])
    config = json.loads((tmp_path / "runs" / "likelihood" / "config.json").read_text())
    assert config["command"] == "likelihood" and Path(config["data"]).resolve() == HUMAN.resolve()
    assert "resuming" not in capsys.readouterr().err


def test_console_script_runs_what_train_py_runs() -> None:
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "regret-rlhf"]
    assert ep.value == "rlhf_commands.cli:main" and ep.load() is train.main
    script = Path(sys.executable).with_name("regret-rlhf")
    if not script.exists():
        pytest.skip("the project is not pip-installed in this environment")
    proc = subprocess.run([str(script), "no-such-command"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: unknown command 'no-such-command'")


def test_gym_make_without_importing_the_package() -> None:
    """Gymnasium 1.x has no plugin entry points: the `module:id` form imports delivery_env (docs/domain.md)."""
    code = """
import gymnasium as gym
from gymnasium.error import NameNotFound, NamespaceNotFound
try:
    gym.make("delivery_env/Delivery-v0")
except NamespaceNotFound:
    print("plain id: not registered before the import")
try:
    gym.make("delivery_env:Delivery-v0")
except NameNotFound:
    print("module form without the namespace: not found")
env = gym.make("delivery_env:delivery_env/Delivery-v0")
print(env.spec.id, env.reset(seed=0)[0] in range(100))
env = gym.make("delivery_env:delivery_env/RandomDelivery-v0", board_seed=3)
print(env.spec.id)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [
        "plain id: not registered before the import",
        "module form without the namespace: not found",
        "delivery_env/Delivery-v0 True",
        "delivery_env/RandomDelivery-v0",
    ]
