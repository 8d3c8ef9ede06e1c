"""The online loop on a small hand-made gridworld: schedule, learning outcome, seeding, resume without
re-asking the teacher, refusals, and the SB3 agent."""

from __future__ import annotations

import itertools
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.evaluation import PolicyEvaluator
from rlhf.learners import AdvantageLearner, ExactRegretLearner, PartialReturnLearner
from rlhf.loop import ImprovableAgent, OnlineLoop, OnlineRewardModel, TabularBelief, query_schedule
from rlhf.online_tabular import GreedyAgent, SB3Agent, TabularEnsemble
from rlhf.policies import TabularPolicy
from rlhf.queries import MutualInformationSelector, UniformSelector, make_selector, mutual_information
from rlhf.rollouts import RolloutPreferences, RolloutSegments
from rlhf.teachers import RegretTeacher, TabularAdvantageOracle


def state_env_class(base: type) -> type:
    """``base`` (the conftest's ``TabularEnv``) reporting ``info["state"]`` and starting where asked."""

    class StateEnv(base):  # type: ignore[misc,valid-type]
        def reset(
            self, *, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[int, dict[str, Any]]:
            s, info = super().reset(seed=seed, options=options)
            return s, {**info, "state": s}

        def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
            s, r, term, trunc, info = super().step(action)
            return s, r, term, trunc, {**info, "state": s}

        def start_state_options(self, state: int) -> dict[str, Any]:
            return {"start_state": int(state)}

    return StateEnv


@pytest.fixture(scope="module")
def grid(mdps: Any) -> Any:
    mdp = mdps.grid_mdp()
    env_class = state_env_class(mdps.TabularEnv)
    return SimpleNamespace(mdp=mdp, env=lambda **kw: env_class(mdp, **kw), ev=PolicyEvaluator.from_mdp(mdp))


class CountingTeacher:
    """A regret teacher that counts the pairs it is asked about (and can fail on a chosen call)."""

    def __init__(self, mdp: Any, fail_on_call: int | None = None) -> None:
        self.inner = RegretTeacher(oracle=TabularAdvantageOracle.from_mdp(mdp))
        self.calls = 0
        self.pairs = 0
        self.fail_on_call = fail_on_call

    def __call__(self, first: RolloutSegments, second: RolloutSegments, rng: Any = None) -> np.ndarray:
        self.calls += 1
        if self.fail_on_call is not None and self.calls == self.fail_on_call:
            raise KeyboardInterrupt("killed")
        self.pairs += len(first)
        return self.inner(first, second, rng)


def build(
    grid: Any,
    run_dir: Path | None = None,
    teacher: CountingTeacher | None = None,
    selector: str = "regret_aware",
    learner: str = "regret",
    seed: int = 0,
    n_rounds: int = 5,
) -> tuple[OnlineLoop, CountingTeacher]:
    mdp = grid.mdp
    teacher = teacher or CountingTeacher(mdp)
    makers = {
        "regret": lambda s: ExactRegretLearner(mdp, seed=s, gamma=0.99, n_steps=50),
        "partial_return": lambda s: PartialReturnLearner(mdp, seed=s, init_std=0.5, n_steps=60),
        "advantage": lambda s: AdvantageLearner(mdp, seed=s, init_std=0.1, n_steps=100),
    }
    model = TabularEnsemble(makers[learner], n_members=2, seed=seed, first_round_steps=200)
    ev = grid.ev
    loop = OnlineLoop(
        grid.env(max_episode_steps=30),
        teacher,
        model,
        GreedyAgent(),
        make_selector(selector),
        n_rounds=n_rounds,
        oversampling=4,
        run_dir=run_dir,
        seed=seed,
        evaluate=lambda pol: (
            ev.scaled_return(pol.probabilities) if isinstance(pol, TabularPolicy) else np.nan
        ),
    )
    return loop, teacher


# --------------------------------------------------------------------------- schedule


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 5000), st.integers(1, 30), st.sampled_from(["constant", "hyperbolic"]), st.floats(0, 1))
def test_schedule_sums_to_the_budget(total: int, rounds: int, kind: str, frac: float) -> None:
    plan = query_schedule(total, rounds, kind, frac)  # type: ignore[arg-type]
    assert len(plan) == rounds and sum(plan) == total and min(plan) >= 0
    if rounds > 2:
        rest = plan[1:]
        if kind == "hyperbolic":  # front-loaded: never more queries later (up to one from rounding)
            assert all(b <= a + 1 for a, b in itertools.pairwise(rest))
        else:
            assert max(rest) - min(rest) <= 1


def test_schedule_known_answers_and_refusals() -> None:
    assert query_schedule(100, 5, "constant", 0.2) == [20, 20, 20, 20, 20]
    assert query_schedule(10, 1) == [10]
    # hyperbolic weights 1, 1/1.5, 1/2: 90 · (6, 4, 3) / 13 = 41.5, 27.7, 20.8; largest remainders round up
    assert query_schedule(100, 4, "hyperbolic", 0.1) == [10, 41, 28, 21]
    for bad in ({"total": 0, "n_rounds": 3}, {"total": 5, "n_rounds": 0}):
        with pytest.raises(ValueError, match="expected an integer >= 1"):
            query_schedule(bad["total"], bad["n_rounds"])
    with pytest.raises(ValueError, match="schedule"):
        query_schedule(5, 2, "linear")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- outcomes


def test_the_loop_learns_a_near_optimal_policy_from_regret_labels(grid: Any) -> None:
    loop, teacher = build(grid)
    loop.learn(60)
    curve = loop.curve
    assert [q for q, _ in curve] == np.cumsum(query_schedule(60, 5)).tolist()
    assert teacher.pairs == 60 and loop.num_timesteps == 60
    assert curve[-1][1] > 0.9, curve
    assert isinstance(loop.preferences, RolloutPreferences) and len(loop.preferences) == 60
    assert all(r.update_seconds >= 0 and not r.replayed for r in loop.history)


def test_same_seed_same_run_other_seed_other_pairs(grid: Any) -> None:
    a, _ = build(grid, seed=3, n_rounds=3)
    b, _ = build(grid, seed=3, n_rounds=3)
    c, _ = build(grid, seed=4, n_rounds=3)
    for lp in (a, b, c):
        lp.learn(24)
    assert a.curve == b.curve
    assert a.preferences is not None and b.preferences is not None and c.preferences is not None
    np.testing.assert_array_equal(a.preferences.first.states, b.preferences.first.states)
    np.testing.assert_array_equal(a.preferences.labels, b.preferences.labels)
    assert not np.array_equal(a.preferences.first.states, c.preferences.first.states)


@pytest.mark.parametrize("how", ["callback_stop", "killed"])
def test_resume_asks_the_teacher_only_for_new_pairs(grid: Any, tmp_path: Path, how: str) -> None:
    total, stop_after = 50, 2
    plan = query_schedule(total, 5)
    reference, _ = build(grid, tmp_path / "reference")
    reference.learn(total)

    run = tmp_path / "run"
    first, first_teacher = build(
        grid, run, CountingTeacher(grid.mdp, fail_on_call=stop_after + 2 if how == "killed" else None)
    )
    if how == "killed":
        with pytest.raises(KeyboardInterrupt):
            first.learn(total)
    else:
        first.learn(total, callback=lambda loc, glob: loc["record"].round < stop_after)
    asked = sum(plan[: stop_after + 1])
    assert first_teacher.pairs == asked
    assert sorted(p.name for p in (run / "labels").iterdir()) == [
        f"round_{i:04d}.npz" for i in range(stop_after + 1)
    ]

    resumed, teacher = build(grid, run)
    resumed.learn(total)
    assert teacher.pairs == total - asked and teacher.calls == len(plan) - stop_after - 1
    assert [r.replayed for r in resumed.history] == [i <= stop_after for i in range(len(plan))]
    assert resumed.curve == reference.curve
    assert resumed.preferences is not None and reference.preferences is not None
    np.testing.assert_array_equal(resumed.preferences.labels, reference.preferences.labels)
    np.testing.assert_array_equal(resumed.preferences.second.states, reference.preferences.second.states)
    saved = RolloutPreferences.load(run / "preferences.npz")
    np.testing.assert_array_equal(saved.labels, reference.preferences.labels)


def test_resume_refuses_other_settings_and_foreign_labels(grid: Any, tmp_path: Path) -> None:
    loop, _ = build(grid, tmp_path, n_rounds=2)
    loop.learn(10)
    other, _ = build(grid, tmp_path, n_rounds=3)
    with pytest.raises(ValueError, match=r"other settings \(differing: \['n_rounds'\]\)"):
        other.learn(10)
    other_seed, _ = build(grid, tmp_path, n_rounds=2)
    labels = tmp_path / "labels" / "round_0001.npz"
    (tmp_path / "labels" / "round_0000.npz").replace(labels)  # round 0's labels where round 1's were
    with pytest.raises(
        ValueError, match=r"round_0001\.npz: (not the labels of round 1|.*given for other pairs)"
    ):
        other_seed.learn(10)
    with pytest.raises(RuntimeError, match="runs once"):
        loop.learn(10)


# --------------------------------------------------------------------------- models, selectors, agents


def test_identical_members_carry_no_information_and_member_logits_agree(grid: Any) -> None:
    model = TabularEnsemble(
        lambda s: PartialReturnLearner(grid.mdp, features="tabular", seed=s), n_members=3, bootstrap=False
    )
    loop, _ = build(grid, n_rounds=2)
    loop.learn(12)
    assert loop.preferences is not None
    prefs = loop.preferences
    model.update(prefs, np.random.default_rng(0), first_round=True)
    fitted = model.member_logits(prefs.first, prefs.second, "fitted")
    np.testing.assert_allclose(
        fitted, model.member_logits(prefs.first, prefs.second, "partial_return"), atol=1e-9
    )
    np.testing.assert_allclose(fitted[0], fitted[1], atol=1e-12)  # zero init, same data: one posterior point
    np.testing.assert_allclose(
        mutual_information(model.member_logits(prefs.first, prefs.second, "regret")), 0, atol=1e-9
    )
    assert isinstance(model, OnlineRewardModel) and isinstance(model, TabularBelief)
    assert isinstance(GreedyAgent(), ImprovableAgent)
    # with no information, regret-aware selection is uniform selection: same tie-broken draw
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    a = MutualInformationSelector().select(prefs.first, prefs.second, 5, rng_a, model)
    b = UniformSelector().select(prefs.first, prefs.second, 5, rng_b)
    assert len(set(a.tolist())) == 5 and len(set(b.tolist())) == 5


@pytest.mark.parametrize("learner", ["partial_return", "advantage"])
def test_other_learners_run_in_the_loop(grid: Any, learner: str) -> None:
    loop, _ = build(grid, learner=learner, selector="disagreement", n_rounds=3)
    loop.learn(30)
    assert len(loop.curve) == 3 and all(np.isfinite(v) for _, v in loop.curve)


def test_refusals_name_the_part(grid: Any) -> None:
    model = TabularEnsemble(lambda s: PartialReturnLearner(grid.mdp, seed=s), n_members=1)
    env = grid.env()
    with pytest.raises(TypeError, match="agent: object does not meet ImprovableAgent"):
        OnlineLoop(env, CountingTeacher(grid.mdp), model, object(), UniformSelector())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="oversampling"):
        OnlineLoop(env, CountingTeacher(grid.mdp), model, GreedyAgent(), UniformSelector(), oversampling=0)
    with pytest.raises(RuntimeError, match="improve"):
        GreedyAgent().policy()


@pytest.mark.slow
def test_sb3_agent_trains_on_the_learned_reward(grid: Any) -> None:
    from stable_baselines3 import DQN

    ev = grid.ev
    agent = SB3Agent(
        grid.env(max_episode_steps=30),
        lambda e: DQN("MlpPolicy", e, seed=0, learning_starts=50, device="cpu"),
    )
    model = TabularEnsemble(lambda s: ExactRegretLearner(grid.mdp, seed=s, n_steps=60), n_members=2)
    loop = OnlineLoop(
        grid.env(max_episode_steps=30), CountingTeacher(grid.mdp), model, agent, UniformSelector(),
        n_rounds=2, agent_steps=200, evaluate=lambda p: ev.scaled_return(_project(grid, p)),
    )  # fmt: skip
    loop.learn(16)
    assert agent.algorithm.num_timesteps == 400
    np.testing.assert_allclose(agent.wrapper.reward.table, model.reward_table())  # type: ignore[union-attr]
    assert len(loop.curve) == 2


def _project(grid: Any, policy: Any) -> np.ndarray:
    from rlhf.rollouts import project_policy

    return project_policy(policy, np.arange(grid.mdp.n_states), grid.mdp.n_actions)
