"""Export: answers → <condition>.npz PreferenceDatasets (first = left on screen; left → 1, right → 0,
same → 0.5, can't tell left out), atomic files, and the round trip into `train.py likelihood`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from elicit_helpers import TOKEN, rows

import train
from elicitation import CONDITIONS, condition_dataset, export_datasets
from rlhf.datasets import PreferenceDataset


def _simulate(client, db_path, pool, n_people: int, rng: np.random.Generator) -> list[tuple]:
    """Participants who answer by their condition's statistic (regret: lower opportunity cost; Σr:
    higher score; no-stats: at random), with some "can't tell". Returns (condition, left, right, choice)
    rows as the participant saw them."""
    seen = []
    for _ in range(n_people):
        p = client.post("/api/participants", json={}).get_json()
        (pid,) = rows(db_path, "SELECT id FROM participants WHERE token = ?", (p["participant"],))[0]
        swapped = dict(
            rows(db_path, "SELECT pair_id, swapped FROM assignments WHERE participant_id = ?", (pid,))
        )
        for pair in p["pairs"]:
            sides = [("first", pool.first, pool.first_stats), ("second", pool.second, pool.second_stats)]
            if swapped[pair]:
                sides.reverse()
            (_, lseg, lst), (_, rseg, rst) = sides
            if p["condition"] == "regret":
                d = rst.regret[pair] - lst.regret[pair]  # > 0: left has less regret
            elif p["condition"] == "sum-of-rewards":
                d = lst.partial_return[pair] - rst.partial_return[pair]
            else:
                d = rng.normal()
            choice = "left" if d > 1e-9 else "right" if d < -1e-9 else "same"
            if rng.random() < 0.1:
                choice = "cant_tell"
            r = client.post(
                "/api/answers", json={"participant": p["participant"], "pair": pair, "choice": choice}
            )
            assert r.status_code == 201
            seen.append(
                (
                    p["condition"],
                    lseg.states[pair].tolist(),
                    rseg.states[pair].tolist(),
                    lseg.actions[pair].tolist(),
                    rseg.actions[pair].tolist(),
                    choice,
                )
            )
    return seen


@pytest.fixture
def simulated(make_app, db_path, pool):
    app = make_app(comprehension_check=False, n_pairs=40, seed=1)
    seen = _simulate(app.test_client(), db_path, pool, 6, np.random.default_rng(0))
    return app, seen


def test_export_labels_follow_what_was_on_screen(simulated, db_path, tmp_path):
    _, seen = simulated
    out = tmp_path / "export"
    result = export_datasets(db_path, out)
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{c}.npz" for c in CONDITIONS)
    label_of = {"left": 1.0, "right": 0.0, "same": 0.5}
    for cond in CONDITIONS:
        ds = PreferenceDataset.load(out / f"{cond}.npz")
        mine = [s for s in seen if s[0] == cond]
        kept = [s for s in mine if s[-1] != "cant_tell"]
        assert ds.metadata["condition"] == cond
        assert len(ds) == len(kept) == result[cond]["n"]
        assert ds.metadata["excluded_cant_tell"] == len(mine) - len(kept) == result[cond]["cant_tell"]
        assert ds.first.states.tolist() == [s[1] for s in kept]
        assert ds.second.states.tolist() == [s[2] for s in kept]
        assert ds.first.actions.tolist() == [s[3] for s in kept]
        assert ds.second.actions.tolist() == [s[4] for s in kept]
        np.testing.assert_array_equal(ds.labels, [label_of[s[-1]] for s in kept])
        assert len(ds.metadata["participants"]) == len(ds)
    # "can't tell" stays in the database
    assert rows(db_path, "SELECT COUNT(*) FROM answers WHERE choice = 'cant_tell'")[0][0] == sum(
        s[-1] == "cant_tell" for s in seen
    )


def test_http_export_equals_the_file_export(simulated, db_path, tmp_path):
    app, _ = simulated
    client = app.test_client()
    r = client.get(f"/export/regret.npz?token={TOKEN}")
    assert r.status_code == 200
    path = tmp_path / "http.npz"
    path.write_bytes(r.data)
    a, b = PreferenceDataset.load(path), condition_dataset(db_path, "regret")
    np.testing.assert_array_equal(a.first.states, b.first.states)
    np.testing.assert_array_equal(a.labels, b.labels)


def test_export_skips_conditions_without_answers_and_refuses_bad_paths(make_app, db_path, tmp_path):
    client = make_app(comprehension_check=False, conditions="sum-of-rewards").test_client()
    p = client.post("/api/participants", json={}).get_json()
    client.post(
        "/api/answers", json={"participant": p["participant"], "pair": p["pairs"][0], "choice": "right"}
    )
    client.post(
        "/api/answers", json={"participant": p["participant"], "pair": p["pairs"][1], "choice": "cant_tell"}
    )
    out = tmp_path / "x"
    result = export_datasets(db_path, out)
    assert [f.name for f in out.iterdir()] == ["sum-of-rewards.npz"]  # no temp files left behind
    assert result["regret"]["n"] == 0 and "path" not in result["regret"]
    ds = PreferenceDataset.load(out / "sum-of-rewards.npz")
    assert ds.labels.tolist() == [0.0]
    assert "stale" not in result["regret"]
    # A file left by an earlier export of another study is reported, not silently passed off as ours.
    (out / "regret.npz").write_bytes((out / "sum-of-rewards.npz").read_bytes())
    assert export_datasets(db_path, out)["regret"]["stale"] == str(out / "regret.npz")
    assert "stale" not in export_datasets(db_path, out)["sum-of-rewards"]
    with pytest.raises(ValueError, match="no such database"):
        export_datasets(tmp_path / "missing.sqlite", out)
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(ValueError, match="not a study database"):
        export_datasets(tmp_path / "junk.sqlite", out)


def test_export_round_trips_into_train_likelihood(simulated, db_path, tmp_path, capsys):
    out, res = tmp_path / "data", tmp_path / "res"
    assert train.main(["elicit-export", "--db", str(db_path), "--out", str(out)]) == 0
    assert train.main(["likelihood", "--data", str(out), "--out", str(res), "--folds", "5"]) == 0
    results = json.loads((res / "results.json").read_text())["conditions"]
    assert set(results) == set(CONDITIONS)
    ce = {c: (results[c]["partial_return"], results[c]["regret"]) for c in results}
    assert {c: results[c]["n"] for c in results} == {
        c: len(condition_dataset(db_path, c)) for c in CONDITIONS
    }
    # Answers given by regret are fitted better by the regret model, and Σr answers by partial return:
    # this fails if the export mixed up left and right or the conditions.
    assert ce["regret"][1] < ce["regret"][0]
    assert ce["sum-of-rewards"][0] < ce["sum-of-rewards"][1]
