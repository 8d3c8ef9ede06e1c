"""The ``authors-released`` protocol: the released code's zeroed terminal-entering features and its V′
labels (rlhf.experiments.protocols.AUTHORS_RELEASED, released_values, without_terminal_entering)."""

from __future__ import annotations

from dataclasses import asdict, replace
from types import SimpleNamespace

import numpy as np
import pytest

from rlhf.experiments.protocol_cells import with_protocol
from rlhf.experiments.protocols import (
    AUTHORS,
    AUTHORS_RELEASED,
    LabelSettings,
    authors_initial_table,
    learn_advantage,
    make_protocol_dataset,
    protocol_by_name,
    released_values,
    without_terminal_entering,
)
from rlhf.labelers import SegmentStatistics
from rlhf.segments import Segments
from rlhf.types import as_tabular_mdp

GAMMA = 0.999


def _line_mdp():
    """0 <-> 1 <-> 2 -> 3 (terminal); action 0 left, 1 right; each move among 0-2 costs 1, entering 3
    pays +5 and nothing else."""
    n, a = 4, 2
    p = np.zeros((n, a, n))
    for s in range(3):
        p[s, 0, max(s - 1, 0)] = 1.0
        p[s, 1, s + 1] = 1.0
    p[3, :, 3] = 1.0
    phi = np.zeros((n, a, n, 2))
    phi[:3, :, :3, 0] = 1.0
    phi[2, 1, 3, 1] = 1.0
    phi *= (p > 0)[..., None]
    return SimpleNamespace(
        transition_matrix=p,
        feature_matrix=phi,
        terminal_mask=np.array([False, False, False, True]),
        initial_state_dist=np.array([1.0, 1.0, 1.0, 0.0]) / 3,
        reward_weights=np.array([-1.0, 5.0]),
    )


def test_released_values_drop_the_terminal_reward():
    m = _line_mdp()
    arrays = as_tabular_mdp(m)
    stats = SegmentStatistics.from_mdp(arrays, None, GAMMA)
    # V* = (−1 − γ + 5γ², −1 + 5γ, 5); V′ drops the +5 of entering 3 (π* still goes right).
    np.testing.assert_allclose(stats.values[:3], [-1 - GAMMA + 5 * GAMMA**2, -1 + 5 * GAMMA, 5.0])
    np.testing.assert_allclose(released_values(arrays, stats), [-1 - GAMMA, -1.0, 0.0, 0.0], atol=1e-12)


def test_released_labels_follow_v_prime_rounded():
    m = _line_mdp()
    d = make_protocol_dataset(
        m,
        2000,
        np.random.default_rng(0),
        noise="noiseless",
        include_absorbing=True,
        protocol=AUTHORS_RELEASED,
    )
    v = np.array([-1 - GAMMA, -1.0, 0.0, 0.0])
    r = np.zeros((4, 2, 4))
    r[:3, :, :3] = -1.0
    r[2, 1, 3] = 5.0

    def score(seg: Segments) -> np.ndarray:
        s, a = seg.states, seg.actions
        pr = r[s[:, :-1], a, s[:, 1:]].sum(axis=1)
        return np.round(pr + v[s[:, -1]] - v[s[:, 0]], 2)

    a, b = score(d.first), score(d.second)
    np.testing.assert_array_equal(d.labels, np.where(a > b, 1.0, np.where(a < b, 0.0, 0.5)))
    assert d.metadata["label_values"] == "released"
    exact = make_protocol_dataset(
        m, 2000, np.random.default_rng(0), noise="noiseless", include_absorbing=True, protocol=AUTHORS
    )
    assert np.array_equal(exact.first.states, d.first.states)
    # Entering the goal earlier is better under A*; V′ charges nothing for reaching it later, so some
    # labels differ (not all: most pairs are ordered the same way).
    differ = np.mean(exact.labels != d.labels)
    assert 0.0 < differ < 0.5


def test_without_terminal_entering_zeroes_only_that_transition():
    term = np.array([False, False, False, True])
    seg = Segments(
        np.array([[1, 2, 3, 3], [0, 1, 2, 1], [2, 3, 3, 3]]), np.array([[1, 1, 0], [1, 1, 0], [1, 0, 0]])
    )
    out = without_terminal_entering(seg, term)
    np.testing.assert_array_equal(out.states, [[1, 3, 3, 3], [0, 1, 2, 1], [3, 3, 3, 3]])
    np.testing.assert_array_equal(out.actions, seg.actions)
    table = np.arange(8.0).reshape(4, 2) + 1.0
    table[3] = 0.0
    score = lambda s: (table[s.states[:, :-1], s.actions] * ~term[s.states[:, :-1]]).sum(axis=1)  # noqa: E731
    # Row 0: (1, right) counts, (2, right) enters 3 and is dropped; row 2 has only the entering move.
    np.testing.assert_allclose(score(out), [table[1, 1], table[0, 1] + table[1, 1] + table[2, 0], 0.0])


def test_released_learner_never_moves_terminal_entering_entries():
    m = _line_mdp()
    d = make_protocol_dataset(
        m, 500, np.random.default_rng(2), noise="noiseless", include_absorbing=True, protocol=AUTHORS_RELEASED
    )
    init = authors_initial_table(4, 2, 0)
    short = replace(AUTHORS_RELEASED.learner, n_steps=50)
    table, _ = learn_advantage(m, d, short, seed=0)
    # (2, right) only ever enters the terminal: it keeps its initial value; the others are trained.
    assert table[2, 1] == pytest.approx(init[2, 1], abs=1e-6)
    assert np.abs(table[:3] - init[:3]).max() > 0.1
    trained, _ = learn_advantage(m, d, replace(AUTHORS.learner, n_steps=50), seed=0)
    assert abs(trained[2, 1] - init[2, 1]) > 0.1


def test_released_protocol_and_cell_keys():
    assert protocol_by_name("authors-released") is AUTHORS_RELEASED
    assert AUTHORS_RELEASED.without_rule == AUTHORS.without_rule
    assert AUTHORS_RELEASED.qlearning == AUTHORS.qlearning
    cell = {
        "experiment": "advantage",
        "mdp": {"name": "x"},
        "learner": {"learning_rate": 0.05},
        "gamma": 0.999,
    }
    # The authors' cells keep the keys they had before the field existed; the released one carries it.
    assert with_protocol(cell, "authors")["learner"] == {
        k: v for k, v in asdict(AUTHORS.learner).items() if k != "train_terminal_entering"
    }
    assert with_protocol(cell, "authors-released")["learner"]["train_terminal_entering"] is False
    with pytest.raises(ValueError, match="values must be"):
        LabelSettings(round_decimals=2, values="bogus")  # type: ignore[arg-type]
