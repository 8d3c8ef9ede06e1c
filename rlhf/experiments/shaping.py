"""Fig. 10: Q-learning with the true r, with A*_r and with Â*_r as reward (thesis §7.4).

For every MDP, tabular Q-learning (:class:`rlhf.qlearning.QLearning`, the reference's settings) is
trained on the same dynamics with one of these rewards:

* ``true_reward`` — the MDP's own reward r;
* ``optimal_advantage`` — the exact A*_r from planning, used as a reward (a potential-based shaping of
  r with potential V*: same optimal policies, Corollary 7.1);
* ``learned_advantage`` — Â*_r learned from regret-labelled preferences (absorbing transitions
  included; :func:`rlhf.experiments.advantage_cells.learn_advantage_table`), used as a reward;
* ``shifted_learned_advantage`` — Â*_r − max_a Â*_r.

Every ``eval_freq`` environment steps the greedy policy of the Q table is scored exactly under the
**true** reward (:class:`rlhf.callbacks.PolicyEvaluationCallback`); the curve's area above it (AAC,
:func:`rlhf.callbacks.area_above_curve`) is 0 for optimal-from-the-start, lower = faster.
:func:`summarize_shaping` compares the per-MDP AAC of each pair of rewards with Wilcoxon tests.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from rlhf.experiments.advantage_cells import (
    AdvantageLearnerSettings,
    advantage_cell,
    check_gamma,
    learn_advantage_table,
)
from rlhf.experiments.domain import EnvironmentDomain, ExperimentDomain, build_mdp, evaluator_for
from rlhf.experiments.seeds import stable_seed
from rlhf.experiments.stats import summarize_scaled_returns, wilcoxon_paired
from rlhf.experiments.sweep import check_sizes_and_labels

__all__ = [
    "AAC_DEFINITION",
    "REWARDS",
    "SHAPING_CELL_VERSION",
    "Reward",
    "ShapingSettings",
    "reward_table",
    "run_shaping_cell",
    "shaping_cells",
    "summarize_shaping",
]

Reward = Literal["true_reward", "optimal_advantage", "learned_advantage", "shifted_learned_advantage"]
REWARDS: tuple[str, ...] = (
    "true_reward",
    "optimal_advantage",
    "learned_advantage",
    "shifted_learned_advantage",
)
SHAPING_CELL_VERSION = 2
"""Version 2: the Â* learner's resolved hyper-parameters are part of the cell."""
AAC_DEFINITION = (
    "mean over the curve of 1 - clip(scaled return, -1, 1) (trapezoid over env steps); "
    "0 = optimal from the start, lower = faster learning"
)


@dataclass(frozen=True)
class ShapingSettings:
    """The grid and Q-learning settings of the Fig.-10 experiment (validated).

    Attributes:
        rewards: rewards to train Q-learning on (deduplicated, in order).
        n_seeds: Q-learning runs (seeds) per MDP and reward.
        total_timesteps: environment steps of each run.
        eval_freq: environment steps between evaluations of the greedy policy.
        max_episode_steps: episode cap.
        learning_rate: Q-learning step size α in (0, 1].
        exploration_initial_eps: ε at the first step.
        size: preference pairs for learning Â*_r.
        labels: kind of synthetic regret labels for Â*_r.
        learner: the Â* learner's settings.
        gamma: discount of Q-learning, A*, the labels and the evaluation, in (0, 1).
        seed: the Â* dataset / learner seed and the base of the Q-learning seeds.
        device: torch device of the Â* learner.
    """

    rewards: tuple[Reward, ...]
    n_seeds: int
    total_timesteps: int
    eval_freq: int
    size: int
    learner: AdvantageLearnerSettings
    max_episode_steps: int = 1000
    learning_rate: float = 0.5
    exploration_initial_eps: float = 0.4
    labels: Literal["noiseless", "stochastic"] = "noiseless"
    gamma: float = 0.999
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        check_sizes_and_labels((self.size,), (self.labels,))
        check_gamma(self.gamma)
        if not self.rewards:
            raise ValueError(f"rewards: expected at least one of {', '.join(REWARDS)}")
        bad = [r for r in self.rewards if r not in REWARDS]
        if bad:
            raise ValueError(f"rewards: unknown reward {bad[0]!r}; expected one of {', '.join(REWARDS)}")
        object.__setattr__(self, "rewards", tuple(dict.fromkeys(self.rewards)))
        if self.total_timesteps < 1 or self.eval_freq < 1 or self.eval_freq > self.total_timesteps:
            raise ValueError(
                "total_timesteps / eval_freq: expected 1 <= eval_freq <= total_timesteps, got "
                f"{self.eval_freq} and {self.total_timesteps}"
            )
        if self.n_seeds < 1:
            raise ValueError(f"n_seeds: expected at least 1, got {self.n_seeds}")
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps: expected at least 1, got {self.max_episode_steps}")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ValueError(f"learning_rate: expected a step size in (0, 1], got {self.learning_rate}")


def shaping_cells(settings: ShapingSettings, specs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One JSON-able cell per (MDP spec, reward, run)."""
    return [
        {
            "experiment": "shaping",
            "version": SHAPING_CELL_VERSION,
            "mdp": dict(spec),
            "reward": reward,
            "run": run,
            "seed": settings.seed,
            "total_timesteps": int(settings.total_timesteps),
            "eval_freq": int(settings.eval_freq),
            "max_episode_steps": int(settings.max_episode_steps),
            "learning_rate": float(settings.learning_rate),
            "exploration_initial_eps": float(settings.exploration_initial_eps),
            "gamma": float(settings.gamma),
            # Only the learned rewards depend on the preference data.
            "advantage": (
                {
                    "size": int(settings.size),
                    "labels": settings.labels,
                    "learner": settings.learner.as_dict(),
                    "device": settings.device,
                }
                if "learned" in reward
                else None
            ),
        }
        for spec in specs
        for reward in settings.rewards
        for run in range(settings.n_seeds)
    ]


def reward_table(
    cell: Mapping[str, Any], domain: ExperimentDomain
) -> tuple[NDArray[np.float64] | None, dict[str, Any]]:
    """The ``(S, A)`` table Q-learning is trained on (None = the env's own reward) and fit facts."""
    from rlhf.planning import value_iteration
    from rlhf.types import RewardMatrix, SparseTransitions, as_tabular_mdp
    from rlhf.wrappers import shift_advantage

    kind = cell["reward"]
    if kind == "true_reward":
        return None, {}
    if kind == "optimal_advantage":
        mdp = build_mdp(domain, cell["mdp"])
        transition = mdp.transition_sparse if isinstance(mdp, SparseTransitions) else mdp.transition_matrix
        reward = mdp.reward_matrix if isinstance(mdp, RewardMatrix) else as_tabular_mdp(mdp).reward_matrix
        vi = value_iteration(transition, reward, mdp.terminal_mask, cell["gamma"])
        return np.asarray(vi.advantages), {}
    adv = cell["advantage"]
    table, info = learn_advantage_table(
        advantage_cell(
            cell["mdp"],
            adv["size"],
            adv["labels"],
            True,
            seed=cell["seed"],
            gamma=cell["gamma"],
            learner=AdvantageLearnerSettings(**adv["learner"]),
            device=adv["device"],
        ),
        domain,
    )
    if kind == "shifted_learned_advantage":
        table = shift_advantage(table)
    return table, info


def run_shaping_cell(cell: Mapping[str, Any], domain: EnvironmentDomain) -> dict[str, Any]:
    """One Q-learning run on one MDP with one reward; the learning curve under the true reward and its AAC."""
    from stable_baselines3.common.logger import Logger

    from rlhf.callbacks import PolicyEvaluationCallback
    from rlhf.qlearning import QLearning
    from rlhf.wrappers import LearnedRewardWrapper

    mdp = build_mdp(domain, cell["mdp"])
    evaluator = evaluator_for(domain, cell["mdp"], cell["gamma"])
    table, info = reward_table(cell, domain)
    env: Any = domain.env(cell["mdp"], int(cell["max_episode_steps"]))
    if table is not None:
        env = LearnedRewardWrapper.tabular_reward(env, table)
    seed = stable_seed(
        "shaping-q", dict(cell["mdp"]), cell["reward"], int(cell["run"]), int(cell["seed"])
    ) % (2**31)
    agent = QLearning(
        env,
        learning_rate=cell["learning_rate"],
        gamma=cell["gamma"],
        exploration_initial_eps=cell["exploration_initial_eps"],
        seed=seed,
        log_interval=10**9,
        logger=Logger(folder=None, output_formats=[]),  # nothing logged (SB3's default makes a temp folder)
    )
    callback = PolicyEvaluationCallback(evaluator, cell["eval_freq"], dump=False)
    t0 = time.perf_counter()
    agent.learn(cell["total_timesteps"], callback=callback)
    seconds = time.perf_counter() - t0
    steps, curve = callback.curve
    result: dict[str, Any] = {
        "timesteps": steps.tolist(),
        "scaled_returns": np.round(curve, 6).tolist(),
        "aac": callback.aac(),
        "final_scaled_return": float(curve[-1]),
        "episodes": int(agent.n_episodes),
        "q_seconds": seconds,
    }
    if table is not None:
        starts = np.asarray(mdp.initial_state_dist) > 0
        result["reward_max_mean"] = float(np.asarray(table).max(axis=1)[starts].mean())
    result.update(info)
    return result


def summarize_shaping(
    cells: Sequence[Mapping[str, Any]], results: Sequence[Mapping[str, Any]], mdp_names: Sequence[str]
) -> dict[str, Any]:
    """Per reward AAC / final scaled return, pairwise Wilcoxon on per-MDP AAC (the body of results.json)."""
    rewards = list(dict.fromkeys(c["reward"] for c in cells))
    aac: dict[str, dict[str, list[float]]] = {r: {n: [] for n in mdp_names} for r in rewards}
    final: dict[str, dict[str, list[float]]] = {r: {n: [] for n in mdp_names} for r in rewards}
    for c, r in zip(cells, results):
        aac[c["reward"]][c["mdp"]["name"]].append(r["aac"])
        final[c["reward"]][c["mdp"]["name"]].append(r["final_scaled_return"])
    aac_mdp = {r: np.array([np.mean(aac[r][n]) for n in mdp_names]) for r in rewards}
    final_mdp = {r: np.array([np.mean(final[r][n]) for n in mdp_names]) for r in rewards}
    per_reward: dict[str, dict[str, Any]] = {
        r: {
            "aac_mean": float(aac_mdp[r].mean()),
            "aac_median": float(np.median(aac_mdp[r])),
            "aac_std": float(aac_mdp[r].std()),
            "final_scaled_return": summarize_scaled_returns(final_mdp[r]),
            "mean_q_seconds": float(
                np.mean([res["q_seconds"] for c, res in zip(cells, results) if c["reward"] == r])
            ),
        }
        for r in rewards
    }
    tests = {
        f"{a}_vs_{b}": wilcoxon_paired(aac_mdp[a], aac_mdp[b]).as_dict()
        for a, b in itertools.combinations(rewards, 2)
    }
    order = sorted(rewards, key=lambda r: -per_reward[r]["aac_mean"])
    per_mdp = [
        {
            "mdp": n,
            **{f"aac_{r}": float(aac_mdp[r][i]) for r in rewards},
            **{f"final_{r}": float(final_mdp[r][i]) for r in rewards},
        }
        for i, n in enumerate(mdp_names)
    ]
    return {
        "aac_definition": AAC_DEFINITION,
        "rewards": per_reward,
        "wilcoxon_aac": tests,
        "aac_ordering_largest_first": order,
        "per_mdp": per_mdp,
    }


def shaping_compute_seconds(results: Sequence[Mapping[str, Any]]) -> float:
    """Summed compute time of shaping cells (Q-learning + learning Â*)."""
    return float(sum(r["q_seconds"] + r.get("train_seconds", 0.0) for r in results))
