"""Preference learners on hand-made MDPs: partial return (Eq. 2), Â* tables (SPEC §4), regret via
successor features (Algorithm 1, Eq. 7) and exact (envelope theorem); the SB3-style API; the
hand-derived gradients against autograd — all through the public API."""

from __future__ import annotations

import csv
import math
import pickle

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from rlhf.evaluation import PolicyEvaluator
from rlhf.labelers import make_synthetic_dataset, regret
from rlhf.learners import (
    AdvantageLearner,
    ExactRegretLearner,
    PartialReturnLearner,
    PreferenceLearner,
    RegretLearner,
)
from rlhf.models import ExactRegret, LinearScore, MLPScore, SuccessorFeatureRegret, TabularScore
from rlhf.policies import GreedyAdvantagePolicy, TabularPolicy
from rlhf.segments import Segments
from rlhf.successor_features import PolicySet
from rlhf.types import as_tabular_mdp


@pytest.fixture(scope="module")
def mdp(mdps):
    return mdps.grid_mdp()


@pytest.fixture(scope="module")
def policy_set(mdp, mdps):
    return mdps.policy_set(mdp, n_policies=40)


@pytest.fixture(scope="module")
def small_dataset(mdp):
    return make_synthetic_dataset(mdp, 300, np.random.default_rng(1))


@pytest.fixture(scope="module")
def evaluator(mdp):
    return PolicyEvaluator.from_mdp(mdp)


KINDS = [
    "pr_reward",
    "pr_tabular",
    "advantage",
    "regret_sf_reward",
    "regret_sf_tabular",
    "regret_exact_reward",
    "regret_exact_tabular",
]


def learned_table(learner: PreferenceLearner) -> np.ndarray:
    return learner.advantage_table if isinstance(learner, AdvantageLearner) else learner.reward_matrix


@pytest.mark.parametrize("kind", KINDS)
def test_probabilities_are_antisymmetric(kind, mdps, mdp, policy_set, small_dataset) -> None:
    learner = mdps.learner(kind, mdp, policy_set, init_std=1.0, seed=3)
    p = learner.predict_proba(small_dataset.first, small_dataset.second)
    q = learner.predict_proba(small_dataset.second, small_dataset.first)
    np.testing.assert_allclose(p + q, 1.0, atol=1e-12)
    assert np.all((p >= 0) & (p <= 1)) and np.std(p) > 0.01
    assert learner.loss(small_dataset) == pytest.approx(learner.loss(small_dataset.swapped()), abs=1e-12)
    # The learned table is 0 on absorbing states (not parameters).
    assert np.all(learned_table(learner)[mdp.terminal_mask] == 0)


@pytest.mark.parametrize("kind", KINDS)
def test_loss_decreases_and_save_load_round_trip(
    kind, mdps, mdp, policy_set, small_dataset, tmp_path
) -> None:
    learner = mdps.learner(kind, mdp, policy_set, n_steps=200)
    before = learner.loss(small_dataset)
    assert before == pytest.approx(math.log(2), abs=1e-12)  # zero initial parameters: uninformed
    learner.learn(small_dataset)
    after = learner.loss(small_dataset)
    assert after < before - 0.1
    assert learner.final_loss_ == pytest.approx(after, abs=1e-12) and learner.best_loss_ <= after
    assert learner.accuracy(small_dataset) > 0.6
    # SB3's meaning of num_timesteps: samples seen (pairs processed); gradient steps are n_updates.
    assert learner.n_updates == 200 and learner.num_timesteps == 200 * len(small_dataset)
    learner.save(tmp_path / "m")
    names = sorted(p.name for p in (tmp_path / "m").iterdir())
    assert {"config.json", "model.pt"} <= set(names)
    assert ("policy_set" in names) == isinstance(learner, RegretLearner)
    back = type(learner).load(tmp_path / "m", mdp, device="cpu")
    assert type(back) is type(learner)
    np.testing.assert_array_equal(learned_table(back), learned_table(learner))
    np.testing.assert_allclose(
        back.predict_proba(small_dataset.first, small_dataset.second),
        learner.predict_proba(small_dataset.first, small_dataset.second),
        atol=1e-12,
    )
    assert (back.num_timesteps, back.n_updates) == (learner.num_timesteps, learner.n_updates)
    # The generic loader dispatches on the saved class; saving again replaces the folder.
    assert type(PreferenceLearner.load(tmp_path / "m", mdp, device="cpu")) is type(learner)
    back.save(tmp_path / "m")


def test_load_refuses_another_mdp_class_or_a_bad_file(mdps, mdp, small_dataset, tmp_path) -> None:
    learner = AdvantageLearner(mdp, n_steps=2, device="cpu").learn(small_dataset)
    learner.save(tmp_path / "a")
    with pytest.raises(ValueError, match="saved for an MDP"):
        AdvantageLearner.load(tmp_path / "a", mdps.grid_mdp(("..G", ".X.")))
    other_terminals = mdps.grid_mdp(("...c.", ".#.X.", "..c..", "X..GG"))
    with pytest.raises(ValueError, match="other terminal states"):
        AdvantageLearner.load(tmp_path / "a", other_terminals)
    with pytest.raises(ValueError, match="holds a 'AdvantageLearner', expected RegretLearner"):
        RegretLearner.load(tmp_path / "a", mdp)
    with pytest.raises(ValueError, match="cannot read the saved config"):
        AdvantageLearner.load(tmp_path / "missing", mdp)
    # Hostile or corrupt state_dicts: one ValueError, never a pickle/zip/EOF error.

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    state = tmp_path / "a" / "model.pt"
    for payload in (b"", b"\x80\x04K", pickle.dumps(Evil()), b"PK\x03\x04garbage"):
        state.write_bytes(payload)
        with pytest.raises(ValueError, match=r"model\.pt: not a readable state_dict"):
            AdvantageLearner.load(tmp_path / "a", mdp)
    torch.save({"score.table": torch.zeros(3)}, state)
    with pytest.raises(ValueError, match="state_dict does not match"):
        AdvantageLearner.load(tmp_path / "a", mdp)
    (tmp_path / "a" / "config.json").write_text("[" * 100_000)
    with pytest.raises(ValueError, match=r"config\.json"):
        AdvantageLearner.load(tmp_path / "a", mdp)
    # Saving never deletes a folder it did not write.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(ValueError, match="holds no saved object"):
        learner.save(tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_callback_stops_training(mdp, small_dataset) -> None:
    calls = []

    def fn(locals_, globals_):
        calls.append(locals_["step"])
        assert np.isfinite(locals_["loss_value"])
        return locals_["step"] < 5

    learner = PartialReturnLearner(mdp, n_steps=100, device="cpu").learn(small_dataset, callback=fn)
    assert calls == [1, 2, 3, 4, 5] and learner.n_updates == 5

    class Stop(BaseCallback):
        def _on_step(self) -> bool:
            return self.n_calls < 3

    cb = Stop()
    learner = ExactRegretLearner(mdp, n_steps=100, device="cpu").learn(small_dataset, callback=cb)
    assert learner.n_updates == 3 and cb.model is learner
    assert cb.num_timesteps == 3 * len(small_dataset)
    with pytest.raises(TypeError, match="callback"):
        learner.learn(small_dataset, callback=42)  # type: ignore[arg-type]


def test_logging_writes_csv_and_tensorboard_with_sb3_keys(mdp, small_dataset, tmp_path) -> None:
    logger = configure(str(tmp_path), ["csv", "tensorboard"])
    AdvantageLearner(mdp, n_steps=20, log_interval=5, logger=logger, device="cpu").learn(small_dataset)
    logger.close()
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    assert {"train/loss", "train/accuracy", "train/beta", "train/n_updates", "time/time_elapsed"} <= set(
        rows[0]
    )
    assert [int(r["train/n_updates"]) for r in rows] == [5, 10, 15, 20]
    assert [int(r["time/total_timesteps"]) for r in rows] == [5 * 300, 10 * 300, 15 * 300, 20 * 300]
    losses = [float(r["train/loss"]) for r in rows]
    assert losses[-1] < losses[0]
    assert all(0 <= float(r["train/accuracy"]) <= 1 for r in rows)
    assert list(tmp_path.glob("events.out.tfevents.*"))


def test_same_seed_same_weights(mdp, small_dataset) -> None:
    def fit(seed: int) -> np.ndarray:
        kw = {"seed": seed, "init_std": 0.5, "n_steps": 30, "batch_size": 64, "device": "cpu"}
        learner = PartialReturnLearner(mdp, **kw).learn(small_dataset)
        assert learner.num_timesteps == 30 * 64
        return learner.weights

    np.testing.assert_array_equal(fit(7), fit(7))
    assert not np.allclose(fit(7), fit(8))


@pytest.mark.parametrize("label_model", ["partial_return", "regret"])
def test_beta_fit_recovers_known_beta(mdp, label_model) -> None:
    true_beta = 0.5
    ds = make_synthetic_dataset(
        mdp, 4000, np.random.default_rng(4), label_model=label_model, noise="stochastic", beta=true_beta
    )
    kw = {
        "beta": "fit",
        "init_params": mdp.reward_weights,
        "fit_reward": False,
        "learning_rate": 0.05,
        "n_steps": 300,
        "device": "cpu",
    }
    learner = (
        PartialReturnLearner(mdp, **kw) if label_model == "partial_return" else ExactRegretLearner(mdp, **kw)
    )
    learner.learn(ds)
    assert learner.beta == pytest.approx(true_beta, rel=0.2)
    np.testing.assert_array_equal(learner.weights, mdp.reward_weights)  # frozen


def test_exact_regret_model_at_true_weights_is_eq5(mdp, evaluator, small_dataset) -> None:
    learner = ExactRegretLearner(mdp, init_params=mdp.reward_weights, device="cpu")
    np.testing.assert_allclose(learner.values(), evaluator.optimal.values, atol=1e-8)
    np.testing.assert_allclose(learner.advantage_matrix(), evaluator.optimal.advantages, atol=1e-8)
    # logit = regret(σ2) − regret(σ1) (Eq. 6).
    first, second = small_dataset.first, small_dataset.second
    delta = regret(second, evaluator.optimal.advantages) - regret(first, evaluator.optimal.advantages)
    p = learner.predict_proba(first, second)
    np.testing.assert_allclose(p, 1 / (1 + np.exp(-delta)), atol=1e-9)


def test_lbfgs_and_minibatch_options_fit(mdp, small_dataset) -> None:
    lb = PartialReturnLearner(
        mdp, features="tabular", optimizer="lbfgs", learning_rate=1.0, n_steps=50, device="cpu"
    )
    assert lb.learn(small_dataset).loss(small_dataset) < 0.2
    mb = ExactRegretLearner(mdp, batch_size=64, n_steps=50, device="cpu")
    assert mb.learn(small_dataset).loss(small_dataset) < 0.5
    assert mb.num_timesteps == 50 * 64 and mb.final_loss_ is None  # no best-loss selection on minibatches


def test_validation_errors(mdp, small_dataset) -> None:
    with pytest.raises(ValueError, match="features"):
        PartialReturnLearner(mdp, features="mlp")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="beta"):
        PartialReturnLearner(mdp, beta=-1.0)
    with pytest.raises(ValueError, match="beta"):
        PartialReturnLearner(mdp, beta="fitted")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gamma"):
        ExactRegretLearner(mdp, gamma=1.0)
    with pytest.raises(ValueError, match="temperature"):
        RegretLearner(mdp, temperature=-1.0)
    with pytest.raises(ValueError, match="init_params"):
        PartialReturnLearner(mdp, init_params=np.zeros(3))
    with pytest.raises(ValueError, match="gradient"):
        PartialReturnLearner(mdp, gradient="finite_differences")  # type: ignore[arg-type]
    with pytest.raises(AttributeError, match="table"):
        _ = PartialReturnLearner(mdp, features="tabular").weights
    with pytest.raises(ValueError, match="num_threads"):
        PartialReturnLearner(mdp, num_threads=0)
    with pytest.raises(TypeError, match="TabularMDP"):
        PartialReturnLearner(object())  # type: ignore[arg-type]

    class Bad:
        first = small_dataset.first
        second = small_dataset.second[:10]
        labels = small_dataset.labels

    with pytest.raises(ValueError, match="same length"):
        PartialReturnLearner(mdp, device="cpu").learn(Bad())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="first, second and labels"):
        PartialReturnLearner(mdp, device="cpu").learn(object())  # type: ignore[arg-type]
    seg = Segments(np.array([[0, 1, 2, 500]]), np.array([[0, 0, 0]]))
    with pytest.raises(ValueError, match="out of range"):
        PartialReturnLearner(mdp, device="cpu").predict_proba(seg, seg)


def test_outcome_near_optimal_behaviour_from_3000_noiseless_regret_preferences(mdps, mdp, evaluator) -> None:
    """r̂ (regret: SF and exact) planned on, and greedy Â*, are near-optimal (> 0.9); every learner hands
    back a policy object that SB3's evaluate_policy runs."""
    ds = make_synthetic_dataset(mdp, 3000, np.random.default_rng(0), label_model="regret", noise="noiseless")
    sf = RegretLearner(mdp, seed=0, device="cpu").learn(ds)
    assert not sf.policy_set.contains(evaluator.optimal_policy)
    exact = ExactRegretLearner(mdp, seed=0, device="cpu").learn(ds)
    adv = AdvantageLearner(mdp, seed=0, device="cpu").learn(ds)
    policies = {"sf": sf.policy(), "exact": exact.policy(), "greedy Â*": adv.greedy_policy()}
    assert isinstance(policies["greedy Â*"], GreedyAdvantagePolicy)
    for name, policy in policies.items():
        assert isinstance(policy, TabularPolicy)
        assert evaluator.scaled_return(policy) > 0.9, name
        assert evaluator.scaled_return(policy.probabilities) == evaluator.scaled_return(policy)
    for learner in (sf, exact, adv):
        assert learner.accuracy(ds) > 0.9
    env = Monitor(mdps.TabularEnv(mdp, max_episode_steps=50))
    mean, _ = evaluate_policy(policies["greedy Â*"], env, n_eval_episodes=5)
    assert mean > 0
    # The advantage learner offers no neutral-named planning on Â* as a reward: only the explicit one.
    assert not hasattr(adv, "policy") and not hasattr(adv, "reward_matrix")
    assert isinstance(adv.policy_from_advantage_as_reward(), TabularPolicy)


@pytest.mark.parametrize("features", ["reward", "tabular"])
def test_sparse_torch_transitions_give_the_dense_model(mdp, policy_set, small_dataset, features) -> None:
    """transition_format="sparse" (what > 2000-state MDPs get) gives the same regret models as dense."""
    kw = {"features": features, "init_std": 0.5, "seed": 2, "device": "cpu"}
    for cls, extra in ((ExactRegretLearner, {}), (RegretLearner, {"policy_set": policy_set})):
        sparse = cls(mdp, transition_format="sparse", **extra, **kw)
        dense = cls(mdp, transition_format="dense", **extra, **kw)
        assert sparse.model.score.sparse_transitions and not dense.model.score.sparse_transitions
        np.testing.assert_allclose(sparse.advantage_matrix(), dense.advantage_matrix(), atol=1e-9)
        np.testing.assert_allclose(
            sparse.predict_proba(small_dataset.first, small_dataset.second),
            dense.predict_proba(small_dataset.first, small_dataset.second),
            atol=1e-12,
        )


ANALYTIC_KINDS = [
    "pr_reward",
    "pr_tabular",
    "advantage",
    "regret_sf_reward",
    "regret_sf_tabular",
    "regret_exact_reward",
    "regret_exact_tabular",
]


def assert_gradients_agree(learner: PreferenceLearner, dataset) -> None:
    loss, expected = learner.gradients(dataset, method="autograd")
    loss2, grads = learner.gradients(dataset, method="analytic")
    assert loss2 == pytest.approx(loss, rel=1e-12)
    assert len(grads) == len(expected)
    for g, e in zip(grads, expected):
        # Eq. 7's softmax at T = 0.001 over ψ of order 1/(1 − γ) makes both gradients accurate only
        # to ~1e-7 of their scale (cancellation); a wrong formula is off by O(1) of it.
        scale = float(np.abs(e).max()) + 1e-300
        np.testing.assert_allclose(g, e, rtol=1e-9, atol=1e-6 * scale)


@pytest.mark.parametrize("kind", ANALYTIC_KINDS)
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"beta": "fit", "beta_init": 0.7, "weight_decay": 0.05},
        {"beta": 2.0, "temperature": 0.0},
        {"fit_reward": False, "beta": "fit"},
    ],
)
def test_hand_derived_gradient_equals_autograd(kind, options, mdps, mdp, policy_set, small_dataset) -> None:
    options = dict(options)
    if not kind.startswith("regret_sf"):
        options.pop("temperature", None)
    assert_gradients_agree(
        mdps.learner(kind, mdp, policy_set, init_std=0.3, seed=3, **options), small_dataset
    )


class _SubclassedExactRegret(ExactRegret):
    """A subclass may change the forward: it gets autograd, not the hand-derived gradient."""


def test_models_without_hand_derived_gradients_say_so(mdp, small_dataset) -> None:
    a = as_tabular_mdp(mdp)
    reward = LinearScore(a.n_features, expected_features=a.expected_features)
    learner = ExactRegretLearner(mdp, model=_SubclassedExactRegret(reward, a), n_steps=20, device="cpu")
    with pytest.raises(ValueError, match="no hand-derived gradient"):
        learner.gradients(small_dataset, method="analytic")
    before = learner.loss(small_dataset)
    assert learner.learn(small_dataset).loss(small_dataset) < before


@pytest.mark.parametrize("kind", ANALYTIC_KINDS)
@pytest.mark.parametrize("batch_size", [None, 64])
def test_fast_path_fits_like_autograd_adam(kind, batch_size, mdps, mdp, policy_set, small_dataset) -> None:
    """The hand-derived gradients stepped by torch.optim.Adam(fused=True) — warm-up, best-loss selection,
    minibatches — fit what autograd + torch.optim.Adam fits."""
    fitted = []
    for gradient in ("autograd", "auto"):
        learner = mdps.learner(
            kind,
            mdp,
            policy_set,
            init_std=0.1,
            n_steps=40,
            warmup_steps=10,
            batch_size=batch_size,
            seed=1,
            gradient=gradient,
        )
        learner.learn(small_dataset)
        assert learner.n_steps_done_ == 40 and learner.n_updates == 40
        fitted.append(learned_table(learner))
    # Equal up to round-off (amplified over the steps by Eq. 7's low-temperature softmax).
    np.testing.assert_allclose(fitted[1], fitted[0], rtol=1e-6, atol=1e-6 * np.abs(fitted[0]).max())


@pytest.mark.parametrize("features", ["reward", "tabular"])
def test_regret_gradient_without_precomputed_maps(mdps, features) -> None:
    """The successor-feature gradient on torch-sparse P and Pᵀ, with Π too large for the precomputed
    (|Π|·S, S·A) map (bmm over M_π instead), equals autograd."""
    mdp = mdps.random_mdp(5, n_states=30, n_actions=4, n_features=3)
    rng = np.random.default_rng(0)
    pols = PolicySet(rng.dirichlet(np.ones(4), size=(300, 30)), np.zeros((300, 0)), 0.9)
    ds = make_synthetic_dataset(mdp, 200, np.random.default_rng(1), gamma=0.9)
    learner = RegretLearner(
        mdp,
        features=features,
        policy_set=pols,
        gamma=0.9,
        transition_format="sparse",
        init_std=0.3,
        device="cpu",
    )
    assert_gradients_agree(learner, ds)


def test_a_new_policy_set_is_used_by_the_fast_path(mdp, policy_set, small_dataset) -> None:
    learner = RegretLearner(mdp, features="tabular", policy_set=policy_set, init_std=0.3, device="cpu")
    assert_gradients_agree(learner, small_dataset)
    learner.set_policy_set(PolicySet(policy_set.policies[:5], policy_set.weights[:5], policy_set.gamma))
    assert len(learner.policy_set) == 5
    assert_gradients_agree(learner, small_dataset)


def test_learners_take_model_objects(mdp, policy_set, small_dataset) -> None:
    """A learner fits the score model it is given (here built by hand), not a string flag's."""
    a = as_tabular_mdp(mdp)
    reward = LinearScore(a.n_features, expected_features=a.expected_features)
    sf = RegretLearner(mdp, model=SuccessorFeatureRegret(reward, a, policy_set), n_steps=50, device="cpu")
    assert sf.model.score.reward is reward
    exact = ExactRegretLearner(
        mdp, model=ExactRegret(TabularScore(a.n_states, a.n_actions, a.terminal_mask), a)
    )
    adv = AdvantageLearner(mdp, model=TabularScore(a.n_states, a.n_actions, a.terminal_mask))
    for learner in (sf, exact, adv):
        learner.learn(small_dataset, n_steps=30)
        assert learner.loss(small_dataset) < math.log(2)


def test_mlp_score_model_learns_from_observation_features(mdp, small_dataset) -> None:
    """An MLP over per-state observation vectors (one-hot here), one head per action, trained by
    autograd under the partial-return form: it fits the preferences and can be read as a table."""
    a = as_tabular_mdp(mdp)
    obs = np.eye(a.n_states)
    net = MLPScore(
        a.n_states,
        a.n_actions,
        hidden_sizes=(32,),
        state_observations=obs,
        terminal_mask=a.terminal_mask,
        generator=torch.Generator().manual_seed(0),
    )
    again = MLPScore(a.n_states, a.n_actions, hidden_sizes=(32,), generator=torch.Generator().manual_seed(0))
    for p, q in zip(net.parameters(), again.parameters()):
        torch.testing.assert_close(p, q)  # seeded initial weights
    learner = PartialReturnLearner(mdp, model=net, learning_rate=0.01, n_steps=200, device="cpu")
    with pytest.raises(ValueError, match="no hand-derived gradient"):
        learner.gradients(small_dataset, method="analytic")
    before = learner.loss(small_dataset)
    # The MLP reads observation vectors: give the batch the one-hot states.
    assert learner.reward_matrix.shape == (a.n_states, a.n_actions)
    assert np.all(learner.reward_matrix[a.terminal_mask] == 0)
    learner.learn(small_dataset)
    assert learner.loss(small_dataset) < before - 0.1
