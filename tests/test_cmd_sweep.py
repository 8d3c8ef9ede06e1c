"""``train.py sweep --quick`` in-process: results.json, plot, summary, resume, user errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import train

REFERENCE_MDPS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "reference_mdps"
# The --quick path (sizes 300 and 1000, both label kinds, both models) on 2 of its 4 MDPs, to keep
# the suite fast: 16 cells.
QUICK = ["sweep", "--quick", "--n-mdps", "2", "--backend", "serial", "--no-progress"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "run"
    code = train.main([*QUICK, "--out", str(out)])
    return code, out


def test_quick_sweep_writes_results_plot_and_summary(quick_run, capsys):
    code, out = quick_run
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert results["sizes"] == [300, 1000]
    assert results["labels"] == ["noiseless", "stochastic"]
    assert results["models"] == ["partial_return", "regret"]
    assert len(results["groups"]) == 2 * 2 * 2
    for g in results["groups"]:
        assert g["n"] == 2
        assert 0.0 <= g["fraction_near_optimal"] <= 1.0
        assert -1.0 <= g["clipped_mean"] <= 1.0 and g["clipped_mean"] >= min(g["mean"], 1.0) - 1e-12
    assert len(results["wilcoxon"]) == 4
    for t in results["wilcoxon"]:
        w = t["wilcoxon"]
        assert 0.0 <= w["pvalue"] <= 1.0 and w["n"] == 2
    assert isinstance(results["checks"]["regret_at_least_partial_return_everywhere"], bool)
    png = (out / "fig7.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    summary = (out / "summary.txt").read_text()
    assert "Wilcoxon" in summary and "noiseless" in summary
    assert len(list((out / "cells").glob("*.json"))) == 16
    config = json.loads((out / "config.json").read_text())
    assert config["resolved"]["n_cells"] == 16


def test_rerun_resumes_without_recomputing(quick_run):
    _, out = quick_run
    before = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    old = json.loads((out / "results.json").read_text())
    assert train.main([*QUICK, "--out", str(out)]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    assert before == after  # no cell file rewritten
    new = json.loads((out / "results.json").read_text())
    assert new["groups"] == old["groups"] and new["wilcoxon"] == old["wilcoxon"]


def test_user_errors_are_one_line(tmp_path, capsys):
    assert train.main(["sweep", "--mdps", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "error: --mdps" in capsys.readouterr().err
    assert train.main(["sweep", "--sizes", "0", "--out", str(tmp_path / "o")]) == 2
    assert "error: --sizes" in capsys.readouterr().err


def test_reference_mdp_folder_source(tmp_path):
    if not REFERENCE_MDPS.is_dir():
        pytest.skip(f"reference MDPs not found at {REFERENCE_MDPS}")
    out = tmp_path / "ref"
    args = [
        "sweep",
        "--mdps",
        str(REFERENCE_MDPS),
        "--mdp-limit",
        "1",
        "--sizes",
        "300",
        "--labels",
        "noiseless",
        "--backend",
        "serial",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert train.main(args) == 0
    results = json.loads((out / "results.json").read_text())
    records = [json.loads(p.read_text()) for p in (out / "cells").glob("*.json")]
    assert {r["cell"]["mdp"]["name"] for r in records} == {"MDP_100"}
    assert {r["cell"]["model"] for r in records} == {"partial_return", "regret"}
    assert all(r["result"]["n_states"] == 50 for r in records)  # MDP_100 is 10 x 5
    assert [g["n"] for g in results["groups"]] == [1, 1]


def test_finished_only_summarises_complete_mdps_without_computing(quick_run, tmp_path):
    import shutil

    _, out = quick_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    cells = sorted((copy / "cells").glob("*.json"))
    records = [json.loads(p.read_text()) for p in cells]
    # Drop one cell of the second MDP: only the first MDP is then complete.
    victim = next(p for p, r in zip(cells, records) if r["cell"]["mdp"]["name"] == "random_1")
    victim.unlink()
    assert train.main([*QUICK, "--out", str(copy), "--finished-only"]) == 0
    results = json.loads((copy / "results.json").read_text())
    assert {g["n"] for g in results["groups"]} == {1}
    assert len(list((copy / "cells").glob("*.json"))) == 15  # nothing computed
