"""``python train.py shaping``: Q-learning with the true r, with A*_r and with Â*_r as reward (thesis Fig. 10).

For every random MDP, tabular Q-learning (:class:`rlhf.qlearning.QLearning`, the reference's settings:
α 0.5, γ 0.999, ε 0.4 × 0.99 per step, episodes ≤ 1000 steps) is trained on the same dynamics with
one of these rewards:

* ``true_reward`` — the MDP's own reward r;
* ``optimal_advantage`` — the exact A*_r from planning, used as a reward (a potential-based shaping of
  r with potential V*: same optimal policies, Corollary 7.1);
* ``learned_advantage`` — Â*_r learned from regret-labelled preferences (absorbing transitions
  included) with the partial-return form, used as a reward (:class:`rlhf.wrappers.LearnedRewardWrapper`);
* ``shifted_learned_advantage`` (optional) — Â*_r − max_a Â*_r.

Every ``--eval-freq`` environment steps the greedy policy of the Q table is scored exactly under the
**true** reward (:class:`rlhf.callbacks.PolicyEvaluationCallback`), giving a scaled-return learning
curve. Its **AAC** (:func:`rlhf.callbacks.area_above_curve`) is the mean of ``1 − clip(curve, −1, 1)``
over the steps: 0 = optimal from the start, lower = learns faster. Paired Wilcoxon tests on the
per-MDP AAC of each pair of rewards.

Thesis (SPEC §8): "AAC(true r) > AAC(A*_r as reward) > AAC(Â*_r as reward), p < 0.00003", i.e. with
AAC as an area *above* the curve, learning with A*_r is faster than with r, and with Â*_r faster
still. The summary states which ordering we measured.

Outputs in ``--out``: ``cells/`` (resumable, one per (MDP, reward, seed)), ``config.json``,
``results.json``, ``fig10_curves.png``, ``fig10_aac.png``, ``summary.txt``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np

from rlhf.experiments.stats import summarize_scaled_returns, wilcoxon_paired
from rlhf.plotting import pyplot, save_figure
from rlhf_commands._advantage_cells import (
    MdpFlags,
    RunFlags,
    advantage_cell,
    check_common,
    default_out,
    fmt_p,
    learn_advantage_table,
    learner_settings,
    quick_specs,
    run_and_report,
    run_config,
)
from rlhf_commands._learn import stable_seed
from rlhf_commands._mdps import build_mdp, evaluator_for
from rlhf_commands._run import pick

Reward = Literal["true_reward", "optimal_advantage", "learned_advantage", "shifted_learned_advantage"]
REWARDS: tuple[str, ...] = (
    "true_reward",
    "optimal_advantage",
    "learned_advantage",
    "shifted_learned_advantage",
)
REWARD_LABELS: dict[str, str] = {
    "true_reward": "true r",
    "optimal_advantage": "A*_r (exact) as reward",
    "learned_advantage": "Â*_r (learned) as reward",
    "shifted_learned_advantage": "shifted Â*_r as reward",
}
SHAPING_CELL_VERSION = 2
"""Version 2: the Â* learner's resolved hyper-parameters are part of the cell (see _advantage_cells)."""
QUICK = {"n_mdps": 3, "total_timesteps": 4000, "eval_freq": 200, "size": 1000, "n_steps": 200}
DEFAULTS = {"total_timesteps": 100_000, "eval_freq": 1000, "size": 10_000}


@dataclass
class _ShapingFlags:
    rewards: tuple[Reward, ...] = ("true_reward", "optimal_advantage", "learned_advantage")
    """Rewards to train Q-learning on (add shifted_learned_advantage for the max-0 variant)."""
    n_seeds: int = 1
    """Q-learning runs (seeds) per MDP and reward; AAC is averaged over them before the tests."""
    total_timesteps: int | None = None
    """Environment steps of each Q-learning run (default 100000; 4000 with --quick)."""
    eval_freq: int | None = None
    """Environment steps between evaluations of the greedy policy (default 1000, i.e. 101 points;
    200 with --quick)."""
    max_episode_steps: int = 1000
    """Episode cap (the reference's 1000)."""
    learning_rate: float = 0.5
    """Q-learning step size α (the reference's --LR 0.5)."""
    exploration_initial_eps: float = 0.4
    """ε at the first step (×0.99 after every step, as the reference)."""
    size: int | None = None
    """Preference pairs for learning Â*_r (regret labels, absorbing transitions included; default
    10000, 1000 with --quick)."""
    labels: Literal["noiseless", "stochastic"] = "noiseless"
    """Kind of synthetic regret labels for Â*_r."""
    advantage_n_steps: int | None = None
    """Optimisation steps of the Â* learner (default: AdvantageLearner's; 200 with --quick)."""
    advantage_learning_rate: float | None = None
    """Adam step size of the Â* learner (default: AdvantageLearner's)."""


@dataclass
class Args(RunFlags, _ShapingFlags, MdpFlags):
    """Fig. 10: Q-learning curves on random MDPs with the true reward, with A*_r and with the learned
    Â*_r as reward; area above each curve (AAC) per MDP and paired Wilcoxon tests."""

    seed: int = 0
    """First board seed, the Â* dataset / learner seed, and the base of the Q-learning seeds."""
    gamma: float = 0.999
    """Discount of Q-learning, A*, the labels and the evaluation."""
    device: str = "auto"
    """Torch device of the Â* learner."""
    out: Path | None = None
    """Run folder (default runs/shaping, or runs/shaping-quick with --quick). Reruns resume."""
    quick: bool = False
    """A small version for tests and CI: 3 MDPs, 4000 steps (eval every 200), Â* from 1000 pairs
    (flags given explicitly win)."""


def _resolve(args: Args) -> tuple[list[dict[str, Any]], list[dict[str, Any]], Path, dict[str, Any]]:
    q = args.quick
    total = pick(
        args.total_timesteps, q, default=DEFAULTS["total_timesteps"], quick_default=QUICK["total_timesteps"]
    )
    eval_freq = pick(args.eval_freq, q, default=DEFAULTS["eval_freq"], quick_default=QUICK["eval_freq"])
    size = pick(args.size, q, default=DEFAULTS["size"], quick_default=QUICK["size"])
    n_steps = pick(args.advantage_n_steps, q, default=None, quick_default=QUICK["n_steps"])
    check_common((size,), (args.labels,), args.gamma)
    if not args.rewards:
        raise ValueError(f"--rewards: expected at least one of {', '.join(REWARDS)}")
    bad = [r for r in args.rewards if r not in REWARDS]
    if bad:
        raise ValueError(f"--rewards: unknown reward {bad[0]!r}; expected one of {', '.join(REWARDS)}")
    if total < 1 or eval_freq < 1 or eval_freq > total:
        raise ValueError(
            f"--total-timesteps / --eval-freq: expected 1 <= eval_freq <= total_timesteps, got {eval_freq} and {total}"
        )
    if args.n_seeds < 1:
        raise ValueError(f"--n-seeds: expected at least 1, got {args.n_seeds}")
    if args.max_episode_steps < 1:
        raise ValueError(f"--max-episode-steps: expected at least 1, got {args.max_episode_steps}")
    if not 0.0 < args.learning_rate <= 1.0:
        raise ValueError(f"--learning-rate: expected a step size in (0, 1], got {args.learning_rate}")
    if n_steps is not None and n_steps < 1:
        raise ValueError(f"--advantage-n-steps: expected at least 1, got {n_steps}")
    specs = quick_specs(args, q, QUICK["n_mdps"])
    rewards = tuple(dict.fromkeys(args.rewards))
    cells = [
        {
            "experiment": "shaping",
            "version": SHAPING_CELL_VERSION,
            "mdp": spec,
            "reward": reward,
            "run": run,
            "seed": args.seed,
            "total_timesteps": int(total),
            "eval_freq": int(eval_freq),
            "max_episode_steps": int(args.max_episode_steps),
            "learning_rate": float(args.learning_rate),
            "exploration_initial_eps": float(args.exploration_initial_eps),
            "gamma": float(args.gamma),
            # Only the learned rewards depend on the preference data.
            "advantage": (
                {
                    "size": int(size),
                    "labels": args.labels,
                    "learner": learner_settings(n_steps, args.advantage_learning_rate),
                    "device": args.device,
                }
                if "learned" in reward
                else None
            ),
        }
        for spec in specs
        for reward in rewards
        for run in range(args.n_seeds)
    ]
    resolved = {
        "n_mdps": len(specs),
        "total_timesteps": total,
        "eval_freq": eval_freq,
        "size": size,
        "advantage_n_steps": n_steps,
        "rewards": list(rewards),
    }
    return specs, cells, default_out(args, "shaping"), run_config("shaping", args, resolved, specs)


def reward_table(cell: Mapping[str, Any]) -> tuple[np.ndarray | None, dict[str, Any]]:
    """The ``(S, A)`` table Q-learning is trained on (None = the env's own reward) and fit facts."""
    from rlhf.planning import value_iteration
    from rlhf.wrappers import shift_advantage

    kind = cell["reward"]
    if kind == "true_reward":
        return None, {}
    mdp = build_mdp(cell["mdp"])
    if kind == "optimal_advantage":
        vi = value_iteration(mdp.transition_sparse, mdp.reward_matrix, mdp.terminal_mask, cell["gamma"])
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
            learner=adv["learner"],
            device=adv["device"],
        )
    )
    if kind == "shifted_learned_advantage":
        table = shift_advantage(table)
    return table, info


def run_shaping_cell(cell: Mapping[str, Any]) -> dict[str, Any]:
    """One Q-learning run on one MDP with one reward; the learning curve under the true reward and its AAC."""
    from gymnasium.wrappers import TimeLimit
    from stable_baselines3.common.logger import Logger

    from delivery_env.env import DeliveryEnv
    from rlhf.callbacks import PolicyEvaluationCallback
    from rlhf.qlearning import QLearning
    from rlhf.wrappers import LearnedRewardWrapper

    mdp = build_mdp(cell["mdp"])
    evaluator = evaluator_for(cell["mdp"], cell["gamma"])
    table, info = reward_table(cell)
    env: Any = TimeLimit(
        DeliveryEnv(board=mdp.board, reward_weights=mdp.reward_weights),
        max_episode_steps=cell["max_episode_steps"],
    )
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
        "episodes": int(agent._episode_num),
        "q_seconds": seconds,
    }
    if table is not None:
        result["reward_max_mean"] = float(
            np.asarray(table).max(axis=1)[np.asarray(mdp.initial_state_dist) > 0].mean()
        )
    result.update(info)
    return result


def summarize(
    cells: list[dict[str, Any]], results: list[dict[str, Any]], specs: list[dict[str, Any]]
) -> dict[str, Any]:
    """results.json content: per reward AAC / final scaled return, pairwise Wilcoxon on per-MDP AAC."""
    names = [s["name"] for s in specs]
    rewards = list(dict.fromkeys(c["reward"] for c in cells))
    aac: dict[str, dict[str, list[float]]] = {r: {n: [] for n in names} for r in rewards}
    final: dict[str, dict[str, list[float]]] = {r: {n: [] for n in names} for r in rewards}
    for c, r in zip(cells, results):
        aac[c["reward"]][c["mdp"]["name"]].append(r["aac"])
        final[c["reward"]][c["mdp"]["name"]].append(r["final_scaled_return"])
    aac_mdp = {r: np.array([np.mean(aac[r][n]) for n in names]) for r in rewards}
    final_mdp = {r: np.array([np.mean(final[r][n]) for n in names]) for r in rewards}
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
        for i, n in enumerate(names)
    ]
    return {
        "aac_definition": "mean over the curve of 1 - clip(scaled return, -1, 1) (trapezoid over env steps); "
        "0 = optimal from the start, lower = faster learning",
        "rewards": per_reward,
        "wilcoxon_aac": tests,
        "aac_ordering_largest_first": order,
        "per_mdp": per_mdp,
    }


def _plots(
    out: Path, cells: list[dict[str, Any]], results: list[dict[str, Any]], summary: dict[str, Any]
) -> None:
    plt = pyplot()

    rewards = list(summary["rewards"])
    colors = {
        "true_reward": "k",
        "optimal_advantage": "tab:blue",
        "learned_advantage": "tab:orange",
        "shifted_learned_advantage": "tab:green",
    }
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for r in rewards:
        curves = [np.clip(res["scaled_returns"], -1, 1) for c, res in zip(cells, results) if c["reward"] == r]
        steps = next(res["timesteps"] for c, res in zip(cells, results) if c["reward"] == r)
        n = min(len(cv) for cv in curves)
        arr = np.array([cv[:n] for cv in curves])
        x = np.asarray(steps[:n])
        ax.plot(
            x,
            arr.mean(axis=0),
            color=colors[r],
            label=f"{REWARD_LABELS[r]} (AAC {summary['rewards'][r]['aac_mean']:.3f})",
        )
        lo, hi = np.percentile(arr, [25, 75], axis=0)
        ax.fill_between(x, lo, hi, color=colors[r], alpha=0.12)
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("scaled return (true r), clipped to [−1, 1]")
    ax.set_title("Fig. 10: Q-learning, mean over MDPs (shaded: quartiles)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    save_figure(fig, out / "fig10_curves.png")
    fig, ax = plt.subplots(figsize=(6, 3.6))
    data = [[row[f"aac_{r}"] for row in summary["per_mdp"]] for r in rewards]
    ax.boxplot(data, showmeans=True)
    ax.set_xticks(range(1, len(rewards) + 1), [REWARD_LABELS[r] for r in rewards], fontsize=7)
    ax.set_ylabel("AAC per MDP (lower = faster)")
    ax.set_title("Fig. 10: area above the learning curve", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    save_figure(fig, out / "fig10_aac.png")


def summary_text(summary: dict[str, Any], n_mdps: int, seconds: float) -> str:
    lines = [
        f"shaping (Fig. 10): {n_mdps} MDPs, {seconds:.1f} s",
        f"AAC = {summary['aac_definition']}",
        "",
    ]
    for r, s in summary["rewards"].items():
        f = s["final_scaled_return"]
        lines.append(
            f"{REWARD_LABELS[r]:<28} AAC mean {s['aac_mean']:.4f} (median {s['aac_median']:.4f}); final scaled return: "
            f"near-optimal {f['fraction_near_optimal']:.2f}, clipped mean {f['clipped_mean']:+.3f}"
        )
    lines.append("")
    for name, t in summary["wilcoxon_aac"].items():
        a, b = name.split("_vs_")
        lines.append(
            f"AAC {REWARD_LABELS[a]} − {REWARD_LABELS[b]}: mean {t['mean_difference']:+.4f} "
            f"(larger on {t['n_x_better']}, smaller on {t['n_y_better']} of {t['n']}), p = {fmt_p(t['pvalue'])}"
        )
    lines.append(
        "AAC ordering, largest (slowest) first: "
        + " > ".join(REWARD_LABELS[r] for r in summary["aac_ordering_largest_first"])
    )
    return "\n".join(lines) + "\n"


def run(args: Args) -> int:
    resolved = _resolve(args)
    return run_and_report(
        args,
        experiment="shaping",
        resolved=resolved,
        cell_fn=run_shaping_cell,
        summarize=lambda cells, results: summarize(cells, results, resolved[0]),
        compute_seconds=lambda results: float(
            sum(r["q_seconds"] + r.get("train_seconds", 0.0) for r in results)
        ),
        plots=_plots,
        summary_text=summary_text,
        figures=("fig10_curves.png", "fig10_aac.png"),
    )
