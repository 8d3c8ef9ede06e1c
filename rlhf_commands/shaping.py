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

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rlhf.experiments.advantage_cells import AdvantageLearnerSettings
from rlhf.experiments.protocol_cells import run_shaping_cell_any, with_protocol
from rlhf.experiments.shaping import (
    Reward,
    ShapingSettings,
    shaping_cells,
    shaping_compute_seconds,
    summarize_shaping,
)
from rlhf.plotting import legend_outside, pyplot, save_figure
from rlhf_commands._advantage import DEFAULT_N_MDPS, run_and_report
from rlhf_commands._flags import (
    MdpFlags,
    RunFlags,
    default_out,
    flag_errors,
    fmt_p,
    mdp_specs,
    pick,
    run_config,
)
from rlhf_commands._mdps import DELIVERY

REWARD_LABELS: dict[str, str] = {
    "true_reward": "true r",
    "optimal_advantage": "A*_r (exact) as reward",
    "learned_advantage": "Â*_r (learned) as reward",
    "shifted_learned_advantage": "shifted Â*_r as reward",
}
SHAPING_CELL = functools.partial(run_shaping_cell_any, domain=DELIVERY)
"""The shaping cell function on the delivery domain (picklable, for the runner's workers)."""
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
    device: str = "auto"
    """Torch device of the Â* learner."""
    protocol: Literal["project", "authors", "authors-released"] = "project"
    """project: ours (QLearning with random tie-breaking, a budget of env steps, Â* from --size pairs);
    authors: the authors' (rlhf.experiments.protocols.AUTHORS: first-index argmax, 1601 episodes
    scored after 0, 20, …, 1600, exact-tie evaluation, their Â* learner, Â* from 100000 pairs unless
    --size; the Q-learning flags above are then unused); authors-released: the authors' plus the
    released code's zeroed terminal-entering features and V′ labels (not a reproduction of Fig. 10)."""


@dataclass
class Args(RunFlags, _ShapingFlags, MdpFlags):
    """Fig. 10: Q-learning curves on random MDPs with the true reward, with A*_r and with the learned
    Â*_r as reward; area above each curve (AAC) per MDP and paired Wilcoxon tests."""

    seed: int = 0
    """First board seed, the Â* dataset / learner seed, and the base of the Q-learning seeds."""
    gamma: float = 0.999
    """Discount of Q-learning, A*, the labels and the evaluation."""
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
    with flag_errors(args, {"n_steps": "--advantage-n-steps", "learning_rate": "--advantage-learning-rate"}):
        learner = AdvantageLearnerSettings.resolve(n_steps, args.advantage_learning_rate)
    with flag_errors(args):
        settings = ShapingSettings(
            rewards=tuple(args.rewards),
            n_seeds=args.n_seeds,
            total_timesteps=int(total),
            eval_freq=int(eval_freq),
            size=int(size),
            learner=learner,
            max_episode_steps=args.max_episode_steps,
            learning_rate=args.learning_rate,
            exploration_initial_eps=args.exploration_initial_eps,
            labels=args.labels,
            gamma=args.gamma,
            seed=args.seed,
            device=args.device,
        )
    specs = mdp_specs(args, q, default_n_mdps=DEFAULT_N_MDPS, quick_n_mdps=QUICK["n_mdps"])
    cells = [
        with_protocol(
            c, args.protocol, n_steps=n_steps, advantage_size=args.size or (QUICK["size"] if q else None)
        )
        for c in shaping_cells(settings, specs)
    ]
    # what the cells use: another protocol replaces the Q-learning budget and the Â* dataset size
    q_cell = next((c["qlearning"] for c in cells if "qlearning" in c), None)
    adv_size = next((c["advantage"]["size"] for c in cells if c.get("advantage") is not None), size)
    resolved = {
        "n_mdps": len(specs),
        "total_timesteps": total if q_cell is None else None,
        "eval_freq": eval_freq if q_cell is None else None,
        "qlearning": q_cell,
        "size": adv_size,
        "advantage_n_steps": n_steps,
        "rewards": list(settings.rewards),
        "protocol": args.protocol,
    }
    return specs, cells, default_out(args, "shaping"), run_config("shaping", args, resolved, specs)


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
    legend_outside(ax, fontsize=8)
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
        cell_fn=SHAPING_CELL,
        summarize=lambda cells, results: summarize_shaping(cells, results, [s["name"] for s in resolved[0]]),
        compute_seconds=shaping_compute_seconds,
        plots=_plots,
        summary_text=summary_text,
        figures=("fig10_curves.png", "fig10_aac.png"),
    )
