"""The Â* learner's step through the pairs' distinct segments (rlhf.learners.advantage.SegmentTableVJP,
rlhf.models.tabular.segment_index) against the generic tabular step: the same differences and
gradients, the same loss trajectory and the same greedy policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import AdvantageLearner, PartialReturnLearner
from rlhf.learners.advantage import SEGMENT_REPEATS, SegmentTableVJP
from rlhf.models import PairBatch, TabularScore, signed_pair_index
from rlhf.models.tabular import segment_index
from rlhf.segments import Segments
from rlhf.types import as_tabular_mdp


def _pairs(mdp, n, seed, exclude_absorbing=False):
    ds = make_synthetic_dataset(mdp, n, np.random.default_rng(seed), exclude_absorbing=exclude_absorbing)
    return ds, PairBatch.from_dataset(ds, as_tabular_mdp(mdp))


def _signed_counts(pairs: PairBatch, n_actions: int, n_entries: int) -> np.ndarray:
    """``X (N, S·A)``: the signed visit counts, built by a plain loop (the known answer)."""
    idx, sign = signed_pair_index(pairs, n_actions)
    x = np.zeros((len(pairs), n_entries))
    for i, row in enumerate(idx.numpy()):
        for j, col in enumerate(row):
            x[i, col] += float(sign[j])
    return x


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_segment_vjp_equals_signed_counts(mdps, slip):
    mdp = mdps.grid_mdp(slip=slip)
    a = as_tabular_mdp(mdp)
    _, pairs = _pairs(mdp, 400, 3)
    init = np.random.default_rng(0).normal(size=(a.n_states, a.n_actions))
    score = TabularScore(a.n_states, a.n_actions, a.terminal_mask, init)
    x = _signed_counts(pairs, a.n_actions, a.n_states * a.n_actions)
    mask = score.mask.numpy().reshape(-1)
    vjp = SegmentTableVJP(score, pairs)
    g_d = torch.tensor(np.random.default_rng(1).normal(size=len(pairs)))
    with torch.no_grad():
        d, back = vjp(None)
        np.testing.assert_allclose(d.numpy(), x @ (init.reshape(-1) * mask), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(back(g_d).numpy().reshape(-1), (x.T @ g_d.numpy()) * mask, atol=1e-12)
        rows = torch.tensor([5, 0, 399, 17, 17])
        d_rows, back_rows = vjp(rows)
        np.testing.assert_allclose(d_rows.numpy(), d.numpy()[rows.numpy()], atol=1e-12)
        expected = (x[rows.numpy()].T @ g_d.numpy()[:5]) * mask
        np.testing.assert_allclose(back_rows(g_d[:5]).numpy().reshape(-1), expected, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 40),
    length=st.integers(1, 4),
    n_states=st.integers(2, 6),
    n_actions=st.integers(1, 3),
    seed=st.integers(0, 2**16),
)
def test_segment_index_reads_back_every_pair(n, length, n_states, n_actions, seed):
    rng = np.random.default_rng(seed)
    term = rng.random(n_states) < 0.3

    def segs() -> Segments:
        return Segments(rng.integers(0, n_states, (n, length + 1)), rng.integers(0, n_actions, (n, length)))

    first, second = segs(), segs()
    table = rng.normal(size=(n_states, n_actions)) * (~term)[:, None]
    score_of = lambda s: table[s.states[:, :-1], s.actions].sum(axis=1)  # noqa: E731
    trainable = torch.tensor(np.repeat(~term, n_actions).astype(float))

    class _A:  # the minimal MDP arrays PairBatch reads
        pass

    arrays = _A()
    arrays.n_states, arrays.n_actions, arrays.terminal_mask = n_states, n_actions, term
    from rlhf.models import SegmentBatch

    def batch(s: Segments) -> SegmentBatch:
        mask = ~term[s.states[:, :-1]]
        return SegmentBatch(
            torch.tensor(s.states[:, :-1]), torch.tensor(s.actions), torch.tensor(s.states[:, 1:]),
            torch.tensor(mask, dtype=torch.float64),
        )  # fmt: skip

    pairs = PairBatch(batch(first), batch(second), torch.full((n,), 0.5, dtype=torch.float64))
    index = segment_index(pairs, n_actions, trainable)
    assert index.n_segments <= 2 * n
    u = index.segment_scores(torch.tensor(table.reshape(-1)))
    np.testing.assert_allclose(u[index.first].numpy(), score_of(first), atol=1e-12)
    np.testing.assert_allclose(u[index.second].numpy(), score_of(second), atol=1e-12)
    # Distinct rows are distinct multisets of trainable entries.
    rows = {tuple(r) for r in index.entries.numpy().tolist()}
    assert len(rows) == index.n_segments


def _trajectory(learner, dataset):
    losses: list[float] = []
    learner.learn(dataset, callback=lambda loc, _glob: losses.append(loc["loss_value"]) or True)
    return np.array(losses)


@pytest.mark.parametrize(
    ("slip", "n", "lr", "exclude", "select_best"),
    [(0.0, 3000, 2.0, False, True), (0.0, 2000, 0.05, True, True), (0.2, 3000, 2.0, False, False)],
)
def test_segment_step_follows_the_generic_step(mdps, slip, n, lr, exclude, select_best):
    """AdvantageLearner (segment step: many repeated segments on a small grid) vs the same table fitted
    by PartialReturnLearner(features="tabular") (the generic tabular step): same loss at every step to
    1e-10 relative, same final table to 1e-9, same greedy policy."""
    mdp = mdps.grid_mdp(("..c.", ".X.G"), slip=slip)
    ds, pairs = _pairs(mdp, n, 4, exclude_absorbing=exclude)
    a = as_tabular_mdp(mdp)
    init = np.random.default_rng(2).uniform(-0.2, 0.2, (a.n_states, a.n_actions))
    kw = dict(learning_rate=lr, n_steps=300, init_params=init, select_best=select_best, seed=0, device="cpu")
    fast = AdvantageLearner(mdp, **kw)
    n_segments = segment_index(pairs, a.n_actions, fast.model.score.mask.reshape(-1)).n_segments
    assert SEGMENT_REPEATS * n_segments <= n  # the segment step is the one used
    generic = PartialReturnLearner(mdp, features="tabular", **kw)
    lf, lg = _trajectory(fast, ds), _trajectory(generic, ds)
    assert lf.shape == lg.shape == (300,)
    np.testing.assert_allclose(lf, lg, rtol=1e-10)
    np.testing.assert_allclose(fast.advantage_table, generic.reward_matrix, rtol=1e-9, atol=1e-9)
    assert fast.loss(ds) == pytest.approx(generic.loss(ds), rel=1e-10)
    greedy = fast.greedy_policy().probabilities
    np.testing.assert_array_equal(
        greedy, AdvantageLearner(mdp, init_params=generic.reward_matrix).greedy_policy().probabilities
    )
    assert lf[-1] < lf[0]


def test_few_repeats_use_the_generic_step(mdps):
    """Fewer pairs than distinct segments: the learner keeps the generic step (same trajectory anyway)."""
    mdp = mdps.random_mdp(0, n_states=30, n_actions=3)
    ds, pairs = _pairs(mdp, 20, 0)
    a = as_tabular_mdp(mdp)
    fast = AdvantageLearner(mdp, n_steps=50, seed=0, device="cpu")
    assert (
        SEGMENT_REPEATS * segment_index(pairs, a.n_actions, fast.model.score.mask.reshape(-1)).n_segments > 20
    )
    generic = PartialReturnLearner(
        mdp, features="tabular", learning_rate=fast.learning_rate, n_steps=50, seed=0, device="cpu"
    )
    np.testing.assert_allclose(_trajectory(fast, ds), _trajectory(generic, ds), rtol=1e-12)
