"""``train.py ablation-s7 --quick`` in-process: the §7 ablation table (authors' protocol → ours)."""

from __future__ import annotations

import json

import train
from rlhf.experiments.ablation_s7 import ABLATION_STEPS

QUICK = ["ablation-s7", "--quick", "--backend", "serial", "--no-progress"]

# quick_run (tests/conftest.py): train.main([*QUICK, "--out", <tmp>/run]) once for this module.


def test_quick_ablation_writes_one_row_per_step(quick_run):
    code, out = quick_run
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    names = [row["step"] for row in results["steps"]]
    assert names == [s.name for s in ABLATION_STEPS]
    table = (out / "ablation.md").read_text()
    assert all(f"| {n} |" in table for n in names)
    for row in results["steps"]:
        (g,) = row["fig9"]
        assert g["n_mdps"] == 3 and g["size"] == 300
        assert 0.0 <= g["greedy_advantage"]["p"] <= 1.0
        f10 = row["fig10"]
        assert f10["n_mdps"] == 3
        assert set(f10["aac_mean"]) == {"true_reward", "optimal_advantage", "learned_advantage"}


def test_steps_that_do_not_touch_a_figure_reuse_the_baseline(quick_run):
    _, out = quick_run
    rows = {r["step"]: r for r in json.loads((out / "results.json").read_text())["steps"]}
    base = rows["authors"]
    # Q-learning settings cannot change Fig. 9, and the without-rule cannot change Fig. 10.
    for name in ("q_tie_break", "budget_unit", "fig10_pairs"):
        assert rows[name]["fig9"] == base["fig9"], name
    assert rows["without_rule"]["fig10"] == base["fig10"]
    # A* and r are Q-learned with the same settings unless the Q-learning changes.
    for name in ("learner", "label_form", "fig10_pairs"):
        for k in ("true_reward", "optimal_advantage"):
            assert rows[name]["fig10"]["aac_mean"][k] == base["fig10"]["aac_mean"][k]


def test_rerun_resumes_with_identical_results(quick_run, capsys):
    _, out = quick_run
    before = json.loads((out / "results.json").read_text())["steps"]
    assert train.main([*QUICK, "--out", str(out)]) == 0
    assert json.loads((out / "results.json").read_text())["steps"] == before


def test_unknown_step_is_one_line_error(tmp_path, capsys):
    assert train.main([*QUICK, "--steps", "nope", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --steps:") and "\n" not in err
