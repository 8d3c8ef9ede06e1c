"""benchmarks/peers: the comparison table and the venv-neutral oracle loader (imitation not needed)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

PEERS = Path(__file__).resolve().parents[1] / "benchmarks" / "peers"


def _load(name: str):  # type: ignore[no-untyped-def]
    if str(PEERS) not in sys.path:
        sys.path.insert(0, str(PEERS))
    spec = importlib.util.spec_from_file_location(f"peers_{name}", PEERS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


compare = _load("compare")
oracle = _load("oracle")


def _write(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data))
    return path


PEER = {
    "env": "CartPole-v1",
    "queries": 100,
    "oracle_return": 500.0,
    "methods": {
        "imitation_regret": {
            "true_return": 480.0,
            "true_return_std": 10.0,
            "curve": [[10, 20.0], [50, 300.0], [100, 480.0]],
            "wall_seconds": 61.4,
            "queries_to_90": [100, None],
        }
    },
}
OURS = {  # issue 10's offline results.json: no curve, one point at n_pairs
    "env": "CartPole-v1",
    "teacher": "regret",
    "n_pairs": 40,
    "methods": {"greedy_advantage": {"true_return": 250.0, "true_return_std": 5.0, "scaled_return": None}},
}


def test_table_known_values(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    peer, ours = _write(tmp_path / "peer.json", PEER), _write(tmp_path / "ours.json", OURS)
    out = tmp_path / "table.md"
    rc = compare.main(
        ["--peer", str(peer), "--ours", str(ours), "--budgets", "5", "40", "60", "100", "--out", str(out)]
    )
    assert rc == 0
    text = out.read_text()
    assert text == capsys.readouterr().out
    rows = {
        line.split(" | ")[1]: line
        for line in text.splitlines()
        if line.startswith("| ours") or line.startswith("| imitation")
    }
    # the last point with queries_used <= budget: 5 -> none, 40 -> 10's, 60 -> 50's, 100 -> 100's
    assert rows["`imitation_regret`"] == (
        "| imitation | `imitation_regret` | — | 20.0 | 300.0 | 480.0 | 480.0 ± 10.0 | 61 | 100, — (1/2 seeds) |"
    )
    assert (
        rows["`greedy_advantage`"]
        == "| ours | `greedy_advantage` | — | 250.0 | 250.0 | 250.0 | 250.0 ± 5.0 | — | — |"
    )
    assert "oracle return 500.0" in text


def test_default_budgets_are_every_curve_point() -> None:
    res = [compare.parse_results(PEER, "imitation", "peer"), compare.parse_results(OURS, "ours", "ours")]
    assert compare.default_budgets(res) == [10, 40, 50, 100]


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 1000), st.floats(-500, 500)), min_size=1, max_size=12),
    st.integers(0, 1100),
)
def test_value_at_is_the_last_point_not_after_the_budget(
    points: list[tuple[int, float]], budget: int
) -> None:
    curve = tuple(sorted(points, key=lambda p: p[0]))
    got = compare.value_at(curve, budget)
    earlier = [r for q, r in curve if q <= budget]
    assert got == (earlier[-1] if earlier else None)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("queries"), "needs 'queries'"),
        (
            lambda d: d["methods"]["imitation_regret"].update(true_return="high"),
            "true_return: expected a finite number",
        ),
        (
            lambda d: d["methods"]["imitation_regret"].update(curve=[[50, 1.0], [10, 2.0]]),
            "must not decrease",
        ),
        (
            lambda d: d["methods"]["imitation_regret"].update(curve=[[1, 2, 3]]),
            "curve[0]: expected [queries_used",
        ),
        (lambda d: d.update(env=3), "'env' must be a non-empty string"),
    ],
)
def test_bad_files_one_line_exit_2(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    mutate,
    message: str,  # type: ignore[no-untyped-def]
) -> None:
    data = json.loads(json.dumps(PEER))
    mutate(data)
    out = tmp_path / "table.md"
    rc = compare.main(["--peer", str(_write(tmp_path / "peer.json", data)), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("compare: ") and message in err
    assert not out.exists()


def test_different_envs_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = {**OURS, "env": "Acrobot-v1"}
    rc = compare.main(
        ["--peer", str(_write(tmp_path / "p.json", PEER)), "--ours", str(_write(tmp_path / "o.json", other))]
    )
    assert rc == 2
    assert "different envs" in capsys.readouterr().err


def test_not_json_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "p.json"
    bad.write_text('{"env": NaN}')
    assert compare.main(["--peer", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err


# --------------------------------------------------------------------------- oracle


def _two_layer() -> tuple[list[np.ndarray], list[np.ndarray]]:
    w0 = np.array([[1.0, -1.0], [0.0, 2.0]])  # 2 inputs -> 2 hidden
    b0 = np.array([0.0, -1.0])
    w1 = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0]])  # 2 hidden -> 3 actions
    b1 = np.array([0.5, 0.0, 0.0])
    return [w0, w1], [b0, b1]


def test_oracle_round_trip_known_advantages(tmp_path: Path) -> None:
    weights, biases = _two_layer()
    oracle.save_oracle(tmp_path / "o", weights, biases, {"env_id": "Toy-v0", "mean_return": 12.5})
    loaded = oracle.load_oracle(tmp_path / "o")
    assert (loaded.obs_dim, loaded.n_actions, loaded.info["hidden"]) == (2, 3, [2])
    obs = np.array([[1.0, 1.0], [0.0, 0.0]])
    # obs (1, 1): hidden relu([1, 1] + [0, -1]) = [1, 0]; Q = [1, 0, 2] + [0.5, 0, 0] = [1.5, 0, 2]
    # obs (0, 0): hidden relu([0, -1]) = [0, 0]; Q = [0.5, 0, 0]
    np.testing.assert_allclose(loaded.q_values(obs), [[1.5, 0.0, 2.0], [0.5, 0.0, 0.0]])
    np.testing.assert_allclose(loaded.advantages(obs), [[-0.5, -2.0, 0.0], [0.0, -0.5, -0.5]])
    assert loaded.greedy(obs).tolist() == [2, 0]
    assert loaded.info["mean_return"] == 12.5


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_oracle_advantages_max_zero(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = oracle.QOracle(
        (rng.normal(size=(4, 8)).astype(np.float32), rng.normal(size=(8, 3)).astype(np.float32)),
        (rng.normal(size=8).astype(np.float32), rng.normal(size=3).astype(np.float32)),
        "relu",
        {},
    )
    obs = rng.normal(size=(16, 4))
    adv = q.advantages(obs)
    assert np.all(adv <= 0)
    np.testing.assert_array_equal(adv.max(axis=1), 0.0)
    np.testing.assert_array_equal(q.greedy(obs), np.argmax(q.q_values(obs), axis=1))


def test_oracle_damaged_folders_refused(tmp_path: Path) -> None:
    weights, biases = _two_layer()
    folder = oracle.save_oracle(tmp_path / "o", weights, biases, {"env_id": "Toy-v0"})
    desc = json.loads((folder / "oracle.json").read_text())
    (folder / "oracle.json").write_text(json.dumps({**desc, "hidden": [3]}))
    with pytest.raises(ValueError, match=r"declares hidden \[3\]; the weights have hidden layers \[2\]"):
        oracle.load_oracle(folder)
    (folder / "oracle.json").write_text(json.dumps({**desc, "format": "sb3.zip"}))
    with pytest.raises(ValueError, match="not a peers Q-network oracle"):
        oracle.load_oracle(folder)
    (folder / "oracle.json").write_text(json.dumps(desc))
    np.savez(
        folder / "q_net.npz",
        w0=np.array([object()], dtype=object),
        b0=np.zeros(2),
        w1=np.zeros((2, 3)),
        b1=np.zeros(3),
    )
    with pytest.raises(ValueError):
        oracle.load_oracle(folder)
    with pytest.raises(ValueError, match="cannot read"):
        oracle.load_oracle(tmp_path / "missing")


def test_oracle_rejects_wrong_observation_width() -> None:
    weights, biases = _two_layer()
    q = oracle.QOracle(
        tuple(np.float32(w) for w in weights), tuple(np.float32(b) for b in biases), "relu", {}
    )
    with pytest.raises(ValueError, match="3 features, the network takes 2"):
        q.q_values(np.zeros((1, 3)))


def test_oracle_is_the_projects_advantage_oracle_on_rollout_segments() -> None:
    import gymnasium as gym

    from rlhf.rollouts import collect_trajectories, fragment
    from rlhf.teachers import AdvantageOracle, RegretTeacher

    rng = np.random.default_rng(0)
    q = oracle.QOracle(
        (rng.normal(size=(4, 16)).astype(np.float32), rng.normal(size=(16, 2)).astype(np.float32)),
        (np.zeros(16, np.float32), np.zeros(2, np.float32)),
        "relu",
        {},
    )
    assert isinstance(q, AdvantageOracle)
    trajs = collect_trajectories(gym.make("CartPole-v1"), None, 400, np.random.default_rng(1))
    first = fragment(trajs, 50, np.random.default_rng(2), length=8)
    second = fragment(trajs, 50, np.random.default_rng(3), length=8)
    adv = q.transition_advantages(first)
    assert first.absorbing.any()  # some windows run past a termination
    assert np.all(adv[first.absorbing] == 0.0)
    live = ~first.absorbing
    flat = first.observations[:, :-1][live]
    np.testing.assert_allclose(adv[live], q.advantages(flat)[np.arange(len(flat)), first.actions[live]])
    labels = RegretTeacher(oracle=q, tie_tol=0.0)(first, second)
    diff = adv.sum(axis=1) - q.transition_advantages(second).sum(axis=1)
    np.testing.assert_array_equal(labels, (np.sign(diff) + 1) / 2)
