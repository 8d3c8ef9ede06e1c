"""ExactRegretLearner's linearised warm start (rlhf.learners.exact_regret; docs/reproduction.md, Fig. 7)."""

from __future__ import annotations

import numpy as np
import pytest

from rlhf.experiments.plateau import loss_along_ray
from rlhf.experiments.sweep import SweepSettings, sweep_cells
from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import ExactRegretLearner

# A 4 × 5 grid (walls '#', pits 'X', coins 'c', goal 'G') with a cheap goal (+2) behind pits, where
# Adam from zeros stops at a loss far above the one the model reaches along c · w_true.
STUCK_ROWS = ("#cc#c", "XX...", ".X#..", "XGX..")
STUCK_WEIGHTS = (-1.0, 2.0, -2.0, 1.0)


@pytest.fixture(scope="module")
def stuck(mdps):
    m = mdps.grid_mdp(rows=STUCK_ROWS, weights=STUCK_WEIGHTS)
    data = make_synthetic_dataset(m, 200, np.random.default_rng(0), label_model="regret", gamma=0.999)
    return m, data


def _fit(m, data, **kw):
    return ExactRegretLearner(m, gamma=0.999, seed=0, device="cpu", **kw).learn(data)


def test_zero_init_is_stuck_and_the_linearised_warm_start_reaches_a_lower_loss(stuck):
    m, data = stuck
    plain = _fit(m, data, warm_start="none")
    _, ray = loss_along_ray(plain, data, np.asarray(m.reward_weights))
    assert plain.best_loss_ > ray + 0.2  # stuck: the model has far better points than where Adam stopped
    warm = _fit(m, data, warm_start="linearised")
    assert warm.best_loss_ < plain.best_loss_ - 0.1
    assert warm.warm_start_loss_ is not None and warm.best_loss_ <= warm.warm_start_loss_ + 1e-12
    assert warm.warm_start_source_ in ("current", "partial_return")
    assert warm.loss(data) == pytest.approx(warm.best_loss_, abs=1e-9)


def test_same_seed_same_bytes(stuck):
    m, data = stuck
    a, b = (_fit(m, data, n_steps=30, warm_start_rounds=3) for _ in range(2))
    assert a.warm_start == "linearised"
    assert a.weights.tobytes() == b.weights.tobytes()
    assert a.warm_start_loss_ == b.warm_start_loss_


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_warm_start_never_ends_above_the_starting_loss(mdps, seed):
    m = mdps.random_mdp(seed)
    data = make_synthetic_dataset(m, 80, np.random.default_rng(seed), label_model="regret", gamma=0.99)
    w0 = np.random.default_rng(seed).normal(size=m.reward_weights.shape)
    start = ExactRegretLearner(m, gamma=0.99, init_params=w0, device="cpu").loss(data)
    warm = ExactRegretLearner(m, gamma=0.99, init_params=w0, n_steps=20, warm_start_rounds=2, device="cpu")
    warm.learn(data)
    # The starting point is one of the candidates and best-loss selection keeps the best point seen.
    assert warm.warm_start_loss_ <= start + 1e-12
    assert warm.best_loss_ <= start + 1e-12


def test_options_are_validated_and_saved(mdps, tmp_path):
    m = mdps.random_mdp(0)
    assert ExactRegretLearner(m, features="tabular", device="cpu").warm_start == "none"
    assert ExactRegretLearner(m, fit_reward=False, beta="fit", device="cpu").warm_start == "none"
    with pytest.raises(ValueError, match="linear"):
        ExactRegretLearner(m, features="tabular", warm_start="linearised", device="cpu")
    with pytest.raises(ValueError, match="warm_start"):
        ExactRegretLearner(m, warm_start="restarts", device="cpu")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="warm_start_rounds"):
        ExactRegretLearner(m, warm_start_rounds=0, device="cpu")
    learner = ExactRegretLearner(m, warm_start="none", warm_start_rounds=3, device="cpu")
    learner.save(tmp_path / "l")
    back = ExactRegretLearner.load(tmp_path / "l", m, device="cpu")
    assert (back.warm_start, back.warm_start_rounds) == ("none", 3)


def test_only_the_exact_arms_regret_cells_record_the_warm_start():
    spec = [{"source": "generator", "seed": 0, "name": "random_0"}]
    exact = sweep_cells(SweepSettings(sizes=(10,), labels=("noiseless",), method="exact"), spec)
    assert {c["model"]: c.get("exact_warm_start") for c in exact} == {
        "partial_return": None,
        "regret": "linearised",
    }
    none = SweepSettings(sizes=(10,), labels=("noiseless",), method="exact", exact_warm_start="none")
    assert [c.get("exact_warm_start") for c in sweep_cells(none, spec)] == [None, "none"]
    sf = sweep_cells(SweepSettings(sizes=(10,), labels=("noiseless",)), spec)
    assert all("exact_warm_start" not in c for c in sf)
    with pytest.raises(ValueError, match="exact_warm_start"):
        SweepSettings(sizes=(10,), exact_warm_start="zeros")  # type: ignore[arg-type]
