"""rlhf.experiments.runner: keys, stored records, resume after an interruption, backends."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from rlhf.experiments.runner import cell_key, load_finished_cells, run_cells

REPO = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- cell functions
# Top-level so the process pool (spawn) and Ray can pickle them. Each call leaves one marker file
# in cell["calls"], so the tests count calls across processes and interrupted runs.


def record_call(cell):
    calls = Path(cell["calls"])
    calls.mkdir(parents=True, exist_ok=True)
    (calls / f"{cell_key(cell)}.{uuid.uuid4().hex}").touch()
    if cell.get("sleep"):
        time.sleep(cell["sleep"])
    if cell.get("fail_flag") and Path(cell["fail_flag"]).exists():
        raise RuntimeError(f"planned failure of x={cell['x']}")
    return {"y": cell["x"] ** 2, "pid": os.getpid()}


def not_a_dict(cell):
    return [cell["x"]]


def calls_per_key(calls: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for p in calls.iterdir():
        key = p.name.split(".")[0]
        out[key] = out.get(key, 0) + 1
    return out


def make_cells(tmp_path: Path, n: int, **extra):
    return [{"x": i, "calls": str(tmp_path / "calls"), **extra} for i in range(n)]


# --------------------------------------------------------------------------- keys


def test_cell_key_is_stable_and_order_free():
    a = {"mdp": 3, "size": 300, "model": "regret", "labels": [1, 2]}
    b = {"labels": (1, 2), "model": "regret", "size": 300, "mdp": 3}
    assert cell_key(a) == cell_key(b)
    assert len(cell_key(a)) == 20 and all(c in "0123456789abcdef" for c in cell_key(a))
    assert cell_key(a) != cell_key({**a, "size": 1000})
    assert cell_key({"x": 1}) != cell_key({"x": "1"})


def test_cell_key_pinned_value():
    """Keys must not change between versions (old run folders stay resumable)."""
    import hashlib

    assert cell_key({"b": 1, "a": [1.5, "z"]}) == hashlib.sha256(b'{"a":[1.5,"z"],"b":1}').hexdigest()[:20]


@pytest.mark.parametrize("bad", [{"x": object()}, {"x": float("nan")}, [1, 2]])
def test_non_json_cells_are_rejected(bad):
    with pytest.raises(ValueError, match="cell"):
        cell_key(bad)


# --------------------------------------------------------------------------- serial runs and records


def test_serial_run_writes_one_record_per_cell(tmp_path):
    cells = make_cells(tmp_path, 5)
    results = run_cells(cells, record_call, tmp_path / "run", backend="serial", progress=False)
    assert [r["y"] for r in results] == [0, 1, 4, 9, 16]
    records = load_finished_cells(tmp_path / "run")
    assert set(records) == {cell_key(c) for c in cells}
    for c in cells:
        rec = json.loads((tmp_path / "run" / "cells" / f"{cell_key(c)}.json").read_text())
        assert rec["cell"] == c and rec["result"]["y"] == c["x"] ** 2
        assert rec["key"] == cell_key(c) and rec["seconds"] >= 0 and rec["format_version"] == 1


def test_rerun_computes_nothing_and_returns_the_same(tmp_path):
    cells = make_cells(tmp_path, 4)
    first = run_cells(cells, record_call, tmp_path / "run", backend="serial", progress=False)
    second = run_cells(cells, record_call, tmp_path / "run", backend="serial", progress=False)
    assert first == second
    assert calls_per_key(tmp_path / "calls") == {cell_key(c): 1 for c in cells}


def test_duplicate_cells_are_computed_once(tmp_path):
    cells = make_cells(tmp_path, 3)
    doubled = cells + [dict(reversed(list(c.items()))) for c in cells]
    results = run_cells(doubled, record_call, tmp_path / "run", backend="serial", progress=False)
    assert [r["y"] for r in results] == [0, 1, 4, 0, 1, 4]
    assert sum(calls_per_key(tmp_path / "calls").values()) == 3
    assert len(list((tmp_path / "run" / "cells").glob("*.json"))) == 3


def test_a_stored_record_for_another_cell_is_an_error(tmp_path):
    cells = make_cells(tmp_path, 1)
    run_cells(cells, record_call, tmp_path / "run", backend="serial", progress=False)
    path = tmp_path / "run" / "cells" / f"{cell_key(cells[0])}.json"
    rec = json.loads(path.read_text())
    rec["cell"]["x"] = 99
    path.write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="differs from the cell"):
        run_cells(cells, record_call, tmp_path / "run", backend="serial", progress=False)


def test_a_non_dict_result_is_an_error(tmp_path):
    with pytest.raises(TypeError, match="expected a dict"):
        run_cells([{"x": 1}], not_a_dict, tmp_path / "run", backend="serial", progress=False)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        run_cells([{"x": 1}], record_call, tmp_path, backend="threads", progress=False)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_workers"):
        run_cells([{"x": 1}], record_call, tmp_path, n_workers=0, progress=False)


# --------------------------------------------------------------------------- resume after interruption


def test_process_pool_resumes_after_a_failing_cell(tmp_path):
    """A cell raises mid-run: finished cells stay stored; the rerun computes only the missing ones."""
    flag = tmp_path / "fail"
    flag.touch()
    cells = make_cells(tmp_path, 6)
    cells[3]["fail_flag"] = str(flag)  # only cell 3 fails while the flag exists
    with pytest.raises(RuntimeError, match="planned failure of x=3") as info:
        run_cells(cells, record_call, tmp_path / "run", backend="process", n_workers=2, progress=False)
    assert any("while running cell" in n for n in getattr(info.value, "__notes__", []))
    done_before = set(load_finished_cells(tmp_path / "run"))
    assert cell_key(cells[3]) not in done_before
    calls_before = calls_per_key(tmp_path / "calls")

    flag.unlink()
    results = run_cells(cells, record_call, tmp_path / "run", backend="process", n_workers=2, progress=False)
    assert [r["y"] for r in results] == [i * i for i in range(6)]
    calls_after = calls_per_key(tmp_path / "calls")
    for key in done_before:  # never recomputed
        assert calls_after[key] == 1
    new_calls = {k: calls_after[k] - calls_before.get(k, 0) for k in calls_after}
    assert {k for k, v in new_calls.items() if v} == {cell_key(c) for c in cells} - done_before
    assert all(v <= 1 for v in new_calls.values())
    assert len(list((tmp_path / "run" / "cells").glob("*.json"))) == 6  # no duplicates
    assert len({r["pid"] for r in results}) >= 1


def test_resume_after_the_process_is_killed(tmp_path):
    """SIGKILL a sweep in the middle; the rerun recomputes only unfinished cells and duplicates nothing."""
    cells = make_cells(tmp_path, 8, sleep=0.3)
    script = textwrap.dedent(
        f"""
        import json, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_experiments_runner import record_call
        from rlhf.experiments.runner import run_cells
        from pathlib import Path
        cells = json.loads({json.dumps(json.dumps(cells))})
        run_cells(cells, record_call, Path({str(tmp_path / "run")!r}), backend="serial", progress=False)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    cells_dir = tmp_path / "run" / "cells"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if cells_dir.is_dir() and len(list(cells_dir.glob("*.json"))) >= 3:
            break
        if proc.poll() is not None:
            pytest.fail(f"the sweep ended early with exit code {proc.returncode}")
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = set(load_finished_cells(tmp_path / "run"))
    assert 3 <= len(done_before) < len(cells)

    results = run_cells(cells, record_call, tmp_path / "run", backend="serial", progress=False)
    assert [r["y"] for r in results] == [i * i for i in range(8)]
    calls = calls_per_key(tmp_path / "calls")
    assert all(calls[k] == 1 for k in done_before)
    assert all(calls[k] <= 2 for k in calls)  # at most the one cell in flight at the kill ran twice
    assert sum(calls.values()) <= len(cells) + 1
    assert sorted(p.stem for p in cells_dir.glob("*.json")) == sorted(cell_key(c) for c in cells)
    assert not list(cells_dir.glob(".*"))  # no temporary files left behind


# --------------------------------------------------------------------------- Ray


def test_ray_missing_gives_install_hint(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(ValueError, match=r"pip install 'regret-rlhf\[ray\]'"):
        run_cells(make_cells(tmp_path, 1), record_call, tmp_path / "run", backend="ray", progress=False)


def test_sigterm_stops_a_process_pool_cleanly(tmp_path):
    """SIGTERM (what schedulers send) stops the pool and its workers; the rerun finishes the rest."""
    cells = make_cells(tmp_path, 8, sleep=0.5)
    script = textwrap.dedent(
        f"""
        import json, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_experiments_runner import record_call
        from rlhf.experiments.runner import run_cells
        from pathlib import Path
        cells = json.loads({json.dumps(json.dumps(cells))})
        try:
            run_cells(cells, record_call, Path({str(tmp_path / "run")!r}), backend="process", n_workers=2,
                      progress=False)
        except KeyboardInterrupt:
            sys.exit(3)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    cells_dir = tmp_path / "run" / "cells"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if cells_dir.is_dir() and len(list(cells_dir.glob("*.json"))) >= 2:
            break
        if proc.poll() is not None:
            pytest.fail(f"the sweep ended early with exit code {proc.returncode}")
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 3
    done_before = set(load_finished_cells(tmp_path / "run"))
    assert len(done_before) < len(cells)
    results = run_cells(cells, record_call, tmp_path / "run", backend="serial", progress=False)
    assert [r["y"] for r in results] == [i * i for i in range(8)]
    calls = calls_per_key(tmp_path / "calls")
    assert all(calls[k] == 1 for k in done_before)
    assert len(list(cells_dir.glob("*.json"))) == 8


# --------------------------------------------------------------------------- processes outliving the driver


def _children(pid: int) -> list[int]:
    """Live (non-zombie) child processes of ``pid`` (Linux /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2 :].split()
            if fields[0] != "Z" and int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_workers_exit_when_the_driver_is_killed(tmp_path):
    """SIGKILL the driver only: its spawn workers and the resource tracker go too (no orphans)."""
    cells = make_cells(tmp_path, 6, sleep=30)
    script = textwrap.dedent(
        f"""
        import json, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_experiments_runner import record_call
        from rlhf.experiments.runner import run_cells
        from pathlib import Path
        cells = json.loads({json.dumps(json.dumps(cells))})
        run_cells(cells, record_call, Path({str(tmp_path / "run")!r}), backend="process", n_workers=2,
                  progress=False)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    calls = tmp_path / "calls"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # both workers are inside a cell
        if calls.is_dir() and len(list(calls.iterdir())) >= 2:
            break
        if proc.poll() is not None:
            pytest.fail(f"the driver ended early with exit code {proc.returncode}")
        time.sleep(0.05)
    children = _children(proc.pid)
    assert len(children) >= 3  # two workers and the resource tracker
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 20
    while any(_alive(c) for c in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [c for c in children if _alive(c)]


# --------------------------------------------------------------------------- Ray = process pool


def test_ray_backend_gives_the_process_backends_results(tmp_path):
    """A local Ray with 2 workers: the same real cells (learning r̂ on random MDPs) give the same
    results as the process pool, and Ray resumes a folder like the other backends."""
    pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'regret-rlhf[ray]'")
    from rlhf_commands import sweep

    args = sweep.Args(n_mdps=2, sizes=(60,), labels=("noiseless",), progress=False)
    specs, sizes, _ = sweep._resolve(args)
    cells = sweep.make_cells(args, specs, sizes)
    assert len(cells) == 4
    by_process = run_cells(
        cells, sweep.SWEEP_CELL, tmp_path / "p", backend="process", n_workers=2, progress=False
    )
    run_cells(cells[:1], sweep.SWEEP_CELL, tmp_path / "r", backend="serial", progress=False)
    by_ray = run_cells(cells, sweep.SWEEP_CELL, tmp_path / "r", backend="ray", n_workers=2, progress=False)

    def science(r):
        return {k: v for k, v in r.items() if not k.endswith("_seconds")}

    assert [science(r) for r in by_ray] == [science(r) for r in by_process]
    assert len(list((tmp_path / "r" / "cells").glob("*.json"))) == 4


# --------------------------------------------------------------------------- phases of one job


def test_phase_cache_is_keyed_by_settings_and_round_trips(tmp_path):
    import numpy as np

    from rlhf.experiments.runner import PhaseCache

    calls = []

    def phase():
        calls.append(1)
        return {"table": np.arange(6.0).reshape(2, 3), "loss": 0.25, "info": {"n": 3}}

    cache = PhaseCache(tmp_path, {"seed": 0, "n": 10})
    first = cache.run("fit", phase)
    assert not cache.reused and cache.done == ["fit"]
    again = PhaseCache(tmp_path, {"n": 10, "seed": 0})  # same settings, any order
    assert again.stored("fit")
    second = again.run("fit", phase)
    assert len(calls) == 1 and again.reused == ["fit"]
    assert second["loss"] == first["loss"] == 0.25 and second["info"] == {"n": 3}
    np.testing.assert_array_equal(second["table"], first["table"])
    other = PhaseCache(tmp_path, {"seed": 1, "n": 10})  # other settings: recomputed
    assert not other.stored("fit")
    other.run("fit", phase)
    assert len(calls) == 2
    (tmp_path / "phases" / "fit.npz").write_bytes(b"PK\x03\x04 broken")
    with pytest.warns(UserWarning, match="will be recomputed"):
        PhaseCache(tmp_path, {"seed": 1, "n": 10}).run("fit", phase)
    assert len(calls) == 3
    interrupted = other.interrupted(5, KeyboardInterrupt())
    assert (
        str(interrupted)
        == f"interrupted: 1 of 5 phases done and kept in {tmp_path}; run the same command again to resume"
    )
    assert interrupted.signum == signal.SIGINT
