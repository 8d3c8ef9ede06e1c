"""Query selectors: known answers on hand-made ensembles, and properties of the scores (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rlhf.queries import (
    DisagreementSelector,
    MutualInformationSelector,
    PairScorer,
    QuerySelector,
    UniformSelector,
    disagreement,
    make_selector,
    mutual_information,
    table_logits,
    top_n,
)
from rlhf.rollouts import RolloutSegments

LOG2 = float(np.log(2.0))


def segments(states: np.ndarray, actions: np.ndarray, absorbing: np.ndarray | None = None) -> RolloutSegments:
    """Tabular segments whose observation is the state index."""
    n, length = actions.shape
    absorbing = np.zeros((n, length), bool) if absorbing is None else absorbing
    return RolloutSegments(
        states.copy(), actions, np.zeros((n, length)), np.zeros((n, length), bool), absorbing, 2, states
    )


class FixedScorer:
    """A scorer that returns given logits for whatever model is asked (and records the model)."""

    def __init__(self, logits: np.ndarray) -> None:
        self.logits = np.asarray(logits, dtype=np.float64)
        self.asked: list[str] = []

    def member_logits(self, first: RolloutSegments, second: RolloutSegments, model: str) -> np.ndarray:
        self.asked.append(model)
        return self.logits


def dummy_pairs(n: int) -> tuple[RolloutSegments, RolloutSegments]:
    s = np.zeros((n, 2), np.int64)
    a = np.zeros((n, 1), np.int64)
    return segments(s, a), segments(s, a)


logit_arrays = st.integers(1, 6).flatmap(
    lambda k: st.integers(1, 8).flatmap(
        lambda n: arrays(np.float64, (k, n), elements=st.floats(-30, 30, allow_nan=False))
    )
)


# --------------------------------------------------------------------------- known answers


def test_identical_members_give_zero_disagreement_and_zero_information() -> None:
    row = np.array([-3.0, 0.0, 0.7, 12.0])
    logits = np.tile(row, (5, 1))
    np.testing.assert_allclose(disagreement(logits), 0.0, atol=1e-15)
    np.testing.assert_allclose(mutual_information(logits), 0.0, atol=1e-12)


def test_maximal_disagreement_scores_highest_and_reaches_the_bounds() -> None:
    # pair 0: members certain and opposed (max); pair 1: agree; pair 2: mildly opposed; pair 3: both unsure.
    logits = np.array([[40.0, 5.0, 1.0, 0.0], [-40.0, 5.0, -1.0, 0.0]])
    d, mi = disagreement(logits), mutual_information(logits)
    assert np.argmax(d) == 0 and np.argmax(mi) == 0
    assert d[0] == pytest.approx(0.25) and mi[0] == pytest.approx(LOG2)
    assert mi[3] == pytest.approx(0.0, abs=1e-12)  # both unsure: the label says nothing about m
    assert mi[1] == pytest.approx(0.0, abs=1e-12)
    assert 0 < mi[2] < mi[0]
    scorer = FixedScorer(logits)
    first, second = dummy_pairs(4)
    rng = np.random.default_rng(0)
    assert MutualInformationSelector().select(first, second, 1, rng, scorer)[0] == 0
    assert DisagreementSelector().select(first, second, 2, rng, scorer).tolist() == [0, 2]
    assert scorer.asked == ["regret", "fitted"]  # regret-aware asks for regret logits


def test_mutual_information_by_hand() -> None:
    # p = (0.9, 0.5): p̄ = 0.7; I = H(0.7) − (H(0.9) + H(0.5)) / 2.
    logits = np.log(np.array([[9.0], [1.0]]))
    h = lambda p: -(p * np.log(p) + (1 - p) * np.log(1 - p))  # noqa: E731
    assert mutual_information(logits)[0] == pytest.approx(h(0.7) - (h(0.9) + h(0.5)) / 2)
    assert disagreement(logits)[0] == pytest.approx(0.04)


def test_table_logits_sum_the_tables_over_real_transitions() -> None:
    g = np.arange(12, dtype=np.float64).reshape(1, 6, 2)  # g[s, a] = 2 s + a
    states = np.array([[0, 1, 2], [3, 4, 4]])
    actions = np.array([[1, 0], [0, 1]])
    absorbing = np.array([[False, False], [False, True]])
    first = segments(states, actions, absorbing)
    second = segments(np.array([[5, 5, 5], [0, 0, 0]]), np.array([[0, 0], [0, 0]]))
    got = table_logits(np.concatenate([g, 2 * g]), first, second, beta=0.5)
    # first: (1 + 2) and (6 + 0 [absorbing]); second: (10 + 10) and 0.
    np.testing.assert_allclose(got, [[0.5 * (3 - 20), 0.5 * 6], [3 - 20, 6]])
    with pytest.raises(ValueError, match="do not fit"):
        table_logits(g[:, :3], first, second)


def test_uniform_selector_is_seeded_and_distinct() -> None:
    first, second = dummy_pairs(50)
    a = UniformSelector().select(first, second, 20, np.random.default_rng(3))
    b = UniformSelector().select(first, second, 20, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert len(set(a.tolist())) == 20 and a.max() < 50
    assert len(UniformSelector().select(first, second, 80, np.random.default_rng(3))) == 50


def test_selectors_meet_the_protocols_and_refuse_bad_input() -> None:
    for name in ("uniform", "disagreement", "regret_aware", "mutual_information"):
        assert isinstance(make_selector(name), QuerySelector)
        assert make_selector(name).name == name
    assert isinstance(FixedScorer(np.zeros((1, 1))), PairScorer)
    first, second = dummy_pairs(3)
    with pytest.raises(ValueError, match="expected one of"):
        make_selector("volume")
    with pytest.raises(TypeError, match="needs a scorer"):
        DisagreementSelector().select(first, second, 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="gave 2 logits for 3 pairs"):
        MutualInformationSelector().select(
            first, second, 1, np.random.default_rng(0), FixedScorer(np.zeros((2, 2)))
        )
    with pytest.raises(ValueError, match="n must be"):
        UniformSelector().select(first, second, -1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="model must be"):
        DisagreementSelector(model="reward")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="NaN"):
        mutual_information(np.array([[np.nan]]))


def test_ties_are_broken_at_random_but_reproducibly() -> None:
    scores = np.zeros(10)
    picks = {tuple(top_n(scores, 3, np.random.default_rng(s)).tolist()) for s in range(20)}
    assert len(picks) > 10
    np.testing.assert_array_equal(
        top_n(scores, 3, np.random.default_rng(1)), top_n(scores, 3, np.random.default_rng(1))
    )
    np.testing.assert_array_equal(
        top_n(np.array([0.0, 3.0, 1.0, 2.0]), 4, np.random.default_rng(0)), [1, 3, 2, 0]
    )


# --------------------------------------------------------------------------- properties


@settings(max_examples=200, deadline=None)
@given(logit_arrays)
def test_scores_are_bounded(logits: np.ndarray) -> None:
    d, mi = disagreement(logits), mutual_information(logits)
    assert np.all(d >= 0) and np.all(d <= 0.25 + 1e-12)
    assert np.all(mi >= 0) and np.all(mi <= LOG2 + 1e-12)


@settings(max_examples=200, deadline=None)
@given(logit_arrays, st.randoms(use_true_random=False))
def test_scores_ignore_swaps_and_member_order(logits: np.ndarray, rnd) -> None:
    perm = list(range(logits.shape[0]))
    rnd.shuffle(perm)
    for score in (disagreement, mutual_information):
        np.testing.assert_allclose(score(-logits), score(logits), atol=1e-10)
        np.testing.assert_allclose(score(logits[perm]), score(logits), atol=1e-10)
        # a copy of the ensemble is the same posterior: scores unchanged
        np.testing.assert_allclose(score(np.concatenate([logits, logits])), score(logits), atol=1e-10)


@settings(max_examples=100, deadline=None)
@given(logit_arrays, st.integers(0, 10), st.integers(0, 2**32 - 1))
def test_selection_returns_the_best_scores(logits: np.ndarray, n: int, seed: int) -> None:
    first, second = dummy_pairs(logits.shape[1])
    picked = MutualInformationSelector().select(
        first, second, n, np.random.default_rng(seed), FixedScorer(logits)
    )
    mi = mutual_information(logits)
    assert len(picked) == min(n, logits.shape[1]) and len(set(picked.tolist())) == len(picked)
    rest = np.setdiff1d(np.arange(logits.shape[1]), picked)
    if len(picked) and len(rest):
        assert mi[picked].min() >= mi[rest].max()
