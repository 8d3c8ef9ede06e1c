"""The Â* learner's full-batch fit on the pairs' sufficient statistics (distinct segments and pairs,
``rlhf.learners._pair_statistics``) against the per-pair autograd path: the same loss trajectory, the
same table and the same greedy policy, with and without absorbing transitions, on a slippery grid too."""

from __future__ import annotations

import numpy as np
import pytest

from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import AdvantageLearner
from rlhf.types import as_tabular_mdp


def _trajectory(learner, dataset):
    losses: list[float] = []
    learner.learn(dataset, callback=lambda loc, _glob: losses.append(loc["loss_value"]) or True)
    return np.array(losses)


@pytest.mark.parametrize(
    ("slip", "n", "lr", "exclude", "select_best"),
    [(0.0, 3000, 2.0, False, True), (0.0, 2000, 0.05, True, True), (0.2, 3000, 2.0, False, False)],
)
def test_statistics_fit_follows_the_per_pair_fit(mdps, slip, n, lr, exclude, select_best):
    """Many repeated segments on a small grid: the statistics path and autograd over every pair give
    the same loss at every step, the same final table and the same greedy policy."""
    mdp = mdps.grid_mdp(("..c.", ".X.G"), slip=slip)
    ds = make_synthetic_dataset(mdp, n, np.random.default_rng(4), exclude_absorbing=exclude)
    a = as_tabular_mdp(mdp)
    init = np.random.default_rng(2).uniform(-0.2, 0.2, (a.n_states, a.n_actions))
    kw = dict(learning_rate=lr, n_steps=300, init_params=init, select_best=select_best, seed=0, device="cpu")
    fast = AdvantageLearner(mdp, **kw)
    per_pair = AdvantageLearner(mdp, gradient="autograd", **kw)
    lf, lp = _trajectory(fast, ds), _trajectory(per_pair, ds)
    assert lf.shape == lp.shape == (300,)
    np.testing.assert_allclose(lf, lp, rtol=1e-8)
    np.testing.assert_allclose(fast.advantage_table, per_pair.advantage_table, rtol=1e-7, atol=1e-7)
    assert fast.loss(ds) == pytest.approx(per_pair.loss(ds), rel=1e-8)
    np.testing.assert_array_equal(fast.greedy_policy().probabilities, per_pair.greedy_policy().probabilities)
    assert lf[-1] < lf[0]
