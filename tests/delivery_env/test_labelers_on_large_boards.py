"""The sparse labelers on delivery boards: the dense path's labels bit for bit on small boards (0/1
features, integer weights: exact arithmetic), and a 100×100 board (10,000 states) labelled without the
dense ``(S, A, S)`` / ``(S, A, S, K)`` arrays (≈ 19 GB)."""

from __future__ import annotations

import numpy as np
import pytest

from delivery_env import generate_random_board
from rlhf.labelers import PartialReturnLabeler, RegretLabeler, make_synthetic_dataset, transition_rewards
from rlhf.planning import value_iteration


@pytest.mark.parametrize("seed, slip", [(0, 0.0), (1, 0.0), (2, 0.1)])
def test_labels_equal_the_dense_path_on_small_boards(seed: int, slip: float) -> None:
    mdp = generate_random_board(seed).compile(slip=slip)
    reward = transition_rewards(mdp.feature_matrix, mdp.reward_weights)
    vi = value_iteration(
        mdp.transition_matrix, (mdp.transition_matrix * reward).sum(2), mdp.terminal_mask, 0.999
    )
    for label_model in ("regret", "partial_return"):
        ds = make_synthetic_dataset(mdp, 2000, np.random.default_rng(seed), label_model=label_model)
        ref = RegretLabeler(vi.advantages) if label_model == "regret" else PartialReturnLabeler(reward)
        np.testing.assert_array_equal(ds.labels, ref(ds.first, ds.second))


def test_a_100_by_100_board_is_labelled_without_dense_arrays() -> None:
    mdp = generate_random_board(0, shape=(100, 100)).compile()
    assert mdp.n_states == 10_000
    for label_model in ("regret", "partial_return"):
        ds = make_synthetic_dataset(mdp, 1000, np.random.default_rng(0), label_model=label_model)
        assert len(ds) == 1000 and 0.0 < float(np.mean(ds.labels == 1.0)) < 1.0
    # cached_property stores what was built: neither dense tensor was ever made
    assert "feature_matrix" not in vars(mdp) and "transition_matrix" not in vars(mdp)
