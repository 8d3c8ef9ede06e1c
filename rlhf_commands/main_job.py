"""``python train.py``: learn Â* and r̂ from synthetic regret preferences, then compare behaviours.

The thesis' second result (§7): a table learned with the partial-return form from regret-generated
preferences is an optimal advantage Â*, best used greedily; prior work mistakes it for a reward and
runs RL on it. This job puts both paths side by side on the delivery task:

1. synthetic preferences (default 3000 pairs of 3-step segments, noiseless regret labels);
2. learn Â* (:class:`~rlhf.learners.AdvantageLearner`), r̂ with the regret model
   (:class:`~rlhf.learners.RegretLearner`) and, for contrast, r̂ with the partial-return model
   (:class:`~rlhf.learners.PartialReturnLearner`), both linear in the 6 reward features;
3. behaviours, all scored by exact policy evaluation under the **true** reward (scaled return:
   1 = optimal, 0 = uniform random):

   ========================================  ===========================================  ==========
   method key                                what                                         env steps
   ========================================  ===========================================  ==========
   ``greedy_advantage``                      argmax_a Â*(s, a)                            0
   ``value_iteration_regret_reward``         value iteration on r̂ (regret model)          0
   ``value_iteration_partial_return_reward`` value iteration on r̂ (partial return)        0
   ``value_iteration_advantage_as_reward``   value iteration on Â* used as a reward       0
   ``value_iteration_shifted_advantage``     value iteration on Â* − max_a Â*             0
   ``q_learning_true_reward``                tabular Q-learning, true reward              ``rl_steps``
   ``q_learning_regret_reward``              Q-learning on r̂ (regret model)               ``rl_steps``
   ``q_learning_advantage_as_reward``        Q-learning on Â* used as a reward            ``rl_steps``
   ``q_learning_shifted_advantage``          Q-learning on Â* − max_a Â*                  ``rl_steps``
   ``q_learning_true_advantage``             Q-learning on the true A* (from planning)    ``rl_steps``
   ``ppo_regret_reward`` / ``dqn_...``       SB3 PPO (or DQN) on r̂ (regret model)         ``sb3_steps``
   ========================================  ===========================================  ==========

The run folder (``--out``, default ``runs/<name>/``, name default ``main-seed<seed>``) gets
``config.json``, ``results.json`` (``{"methods": {key: {"scaled_return", "aac", ...}}}``; ``aac`` is
``null`` for zero-sample methods), ``curves.png``, ``heatmaps.png``, ``tables.npz`` (learned and true
tables, Q tables), ``dataset.npz``, ``tensorboard/<method>/`` (events + ``progress.csv``) and
``timing.json``. Everything in ``results.json`` is a function of the flags: the same ``--seed`` gives
the same file (run times live in ``timing.json``).

The folder belongs to this command (another command's ``--out`` is refused) and is locked while the
job runs. Each finished learner and RL run is kept in ``phases/`` keyed by the flags, so a rerun after
Ctrl-C (or a crash) resumes with the phases not yet done and writes the same ``results.json``.

``--seeds 0 1 2`` runs the whole job once per seed, each in ``<out>/seed<k>/`` (a complete single-seed
run folder, resumable on its own), then writes ``<out>/results.json`` with every method's mean over
seeds and a 95 % Student-t band (:mod:`rlhf.aggregate`) beside the per-seed values, and
``<out>/curves.png`` with mean lines and shaded bands (default name ``main-seeds0-1-2``).
"""

from __future__ import annotations

import math
import shutil
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3.common.logger import configure

import delivery_env  # noqa: F401  (registers the env ids)
from delivery_env import delivery_task
from delivery_env.heatmaps import BoardPanel, plot_board_heatmaps
from delivery_env.mdp import DeliveryMDP
from rlhf.aggregate import BAND_DESCRIPTION, aggregate_methods, seed_band
from rlhf.callbacks import PolicyEvaluationCallback, area_above_curve
from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.runner import PhaseCache, RunInterrupted, run_folder
from rlhf.io import read_json, write_json, write_npz
from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import AdvantageLearner, ExactRegretLearner, PartialReturnLearner, RegretLearner
from rlhf.plotting import plot_learning_curves
from rlhf.policies import GreedyAdvantagePolicy, policy_from_reward
from rlhf.qlearning import QLearning
from rlhf.sb3_agents import train_sb3
from rlhf.wrappers import LearnedRewardWrapper, LinearFeatureReward, RewardTable, shift_advantage

ENV_ID = "delivery_env/Delivery-v0"
PHASES_VERSION = 1
"""Bump when the meaning of a stored phase changes, so old ``phases/`` records are not reused."""

LABELS = {
    "greedy_advantage": "greedy Â* (0 env steps)",
    "value_iteration_regret_reward": "value iteration on r̂ (regret)",
    "value_iteration_partial_return_reward": "value iteration on r̂ (partial return)",
    "value_iteration_advantage_as_reward": "value iteration on Â* as reward",
    "value_iteration_shifted_advantage": "value iteration on shifted Â*",
    "q_learning_true_reward": "Q-learning, true reward",
    "q_learning_regret_reward": "Q-learning, r̂ (regret)",
    "q_learning_advantage_as_reward": "Q-learning, Â* as reward",
    "q_learning_shifted_advantage": "Q-learning, shifted Â* (max_a = 0)",
    "q_learning_true_advantage": "Q-learning, true A* as reward (reference)",
    "ppo_regret_reward": "PPO (SB3), r̂ (regret)",
    "dqn_regret_reward": "DQN (SB3), r̂ (regret)",
}


@dataclass
class Args:
    """The main job: on the delivery task, learn Â* and r̂ from synthetic preferences, then compare
    greedy Â* (no RL), value iteration on each r̂, Q-learning on the true reward / r̂ / Â* / shifted Â*,
    and an SB3 agent on r̂, by scaled return under the true reward and learning curves."""

    n_pairs: int = 3000
    """Number of synthetic preference pairs (segment pairs with uniformly random starts and actions)."""
    label_model: Literal["regret", "partial_return"] = "regret"
    """Model that generates the synthetic labels from the true reward (regret: Eq. 5-6; partial
    return: Eq. 2)."""
    noise: Literal["noiseless", "stochastic"] = "noiseless"
    """Noiseless labels (sign of the score difference, ties 0.5) or stochastic (a Bernoulli draw from
    logistic(beta * difference))."""
    beta: float = 1.0
    """Boltzmann scale of stochastic labels (> 0)."""
    segment_length: int = 3
    """Transitions per segment (the thesis uses 3)."""
    exclude_absorbing: bool = False
    """Resample segments that contain transitions from the absorbing state (thesis Figs. 8-9)."""
    seed: int | None = None
    """Seed of everything: segments, labels, learner initialisation, Q-learning, SB3 (default 0)."""
    seeds: tuple[int, ...] | None = None
    """Several seeds (e.g. --seeds 0 1 2; not with --seed): the whole job once per seed, each in
    <out>/seed<k>/, and <out>/results.json and curves.png with the mean over seeds and a 95% Student-t
    confidence band. Default name main-seeds<k1>-<k2>-..."""
    advantage_steps: int | None = None
    """Optimisation steps of the Â* learner (full-batch Adam); default: the learner's own."""
    reward_steps: int | None = None
    """Optimisation steps of each r̂ learner (regret and partial return); default: each learner's own."""
    learning_rate: float | None = None
    """Adam step size of all three learners; default: each learner's own."""
    regret_method: Literal["successor_features", "exact"] = "successor_features"
    """How the regret learner gets V̂*: successor features over a random policy set (Algorithm 1) or
    exact re-planning at each step."""
    rl_steps: int = 60_000
    """Environment steps of each Q-learning run."""
    sb3_algorithm: Literal["ppo", "dqn", "none"] = "ppo"
    """Stable-Baselines3 agent trained on r̂ (regret), or none."""
    sb3_steps: int = 60_000
    """Environment steps of the SB3 agent."""
    eval_freq: int = 1000
    """Environment steps between evaluations of the greedy policy (learning-curve resolution)."""
    name: str | None = None
    """Run name; default main-seed<seed> (main-seeds<k1>-<k2>-... with --seeds)."""
    out: Path | None = None
    """Run folder; default runs/<name>/. A rerun with the same flags resumes (finished phases are kept
    in phases/); another command's run folder is refused."""
    progress: bool = True
    """Show progress bars (on stderr) for the long phases."""


def _check(args: Args) -> None:
    def positive_int(name: str, value: int, minimum: int = 1) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= {minimum}, got {value!r}")

    positive_int("n_pairs", args.n_pairs, 2)
    if args.seed is not None:
        positive_int("seed", args.seed, 0)
    if args.seeds is not None:
        if args.seed is not None:
            raise ValueError("--seed and --seeds: give one of them (--seeds 0 1 2 runs seeds 0, 1 and 2)")
        for value in args.seeds:
            positive_int("seeds", value, 0)
        if len(args.seeds) < 2 or len(set(args.seeds)) != len(args.seeds):
            raise ValueError(
                f"--seeds: expected at least 2 distinct seeds, got {list(args.seeds)} (use --seed for one)"
            )
    positive_int("segment_length", args.segment_length)
    for name in ("advantage_steps", "reward_steps"):
        if getattr(args, name) is not None:
            positive_int(name, getattr(args, name))
    if args.learning_rate is not None and not (args.learning_rate > 0 and math.isfinite(args.learning_rate)):
        raise ValueError(f"--learning-rate: expected a positive finite number, got {args.learning_rate}")
    positive_int("rl_steps", args.rl_steps, 0)
    positive_int("sb3_steps", args.sb3_steps, 0)
    positive_int("eval_freq", args.eval_freq)
    if not (args.beta > 0 and math.isfinite(args.beta)):
        raise ValueError(f"--beta: expected a positive finite number, got {args.beta}")


def _enter_rewards(mdp: DeliveryMDP, reward_weights: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(S,)``: the reward for entering each cell under weights ``w`` (NaN for houses)."""
    from delivery_env.board import ENTER_FEATURES

    codes = mdp.board.tiles.ravel().astype(np.int64)
    out = ENTER_FEATURES[codes] @ np.asarray(reward_weights, dtype=np.float64)
    out[mdp.board.blocking_mask.ravel()] = np.nan
    return out


def _logger(folder: Path):  # type: ignore[no-untyped-def]
    return configure(str(folder), ["tensorboard", "csv"])


_RL_RUNS: tuple[tuple[str, str, str], ...] = (
    ("q_learning_true_reward", "true reward", "true_reward"),
    ("q_learning_regret_reward", "r̂ (regret)", "regret_reward"),
    ("q_learning_advantage_as_reward", "Â* as reward", "advantage_as_reward"),
    ("q_learning_shifted_advantage", "shifted Â*", "shifted_advantage"),
    ("q_learning_true_advantage", "the true A* (planning) as reward", "true_advantage"),
)
"""The Q-learning runs: (method key, description, reward)."""


class _Phase:
    """Prints a phase header (saying when the phase is reused from an earlier run) and records its wall time."""

    def __init__(
        self, timing: dict[str, float], name: str, text: str, cache: PhaseCache | None = None
    ) -> None:
        self.timing, self.name, self.text = timing, name, text
        self.reused = cache is not None and cache.stored(name)

    def __enter__(self) -> _Phase:
        note = " (kept from an earlier run)" if self.reused else ""
        print(f"[{self.name}] {self.text}{note}", flush=True)
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.timing[self.name] = round(time.perf_counter() - self.start, 3)


def _phase_names(args: Args) -> list[str]:
    """The cached phases of a run with these flags, in order."""
    names = ["learn_advantage", "learn_regret_reward", "learn_partial_return_reward"]
    if args.rl_steps > 0:
        names += [key for key, _, _ in _RL_RUNS]
    if args.sb3_algorithm != "none" and args.sb3_steps > 0:
        names.append(f"{args.sb3_algorithm}_regret_reward")
    return names


def run(args: Args) -> int:
    _check(args)
    if args.seeds is not None:
        return _run_seeds(args)
    args = replace(args, seed=0 if args.seed is None else args.seed)
    name = args.name or f"main-seed{args.seed}"
    out = Path(args.out) if args.out is not None else Path("runs") / name
    with run_folder(out, "main") as folder:
        # A previous run's results must not sit beside this run's config.json if this run fails.
        for stale in ("results.json", "timing.json"):
            (out / stale).unlink(missing_ok=True)
        folder.write_config({"name": name, **asdict(args), "out": str(out), "env_id": ENV_ID})
        settings = {k: v for k, v in asdict(args).items() if k not in ("name", "out", "progress", "seeds")}
        cache = PhaseCache(out, {**settings, "env_id": ENV_ID}, version=PHASES_VERSION)
        names = _phase_names(args)
        stored = [n for n in names if cache.stored(n)]
        if stored:
            print(
                f"resuming: {len(stored)} of {len(names)} phases already done in {out}",
                file=sys.stderr,
                flush=True,
            )
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # reproducible reductions, and polite on a shared machine
        try:
            return _run(args, name, out, cache)
        except KeyboardInterrupt as e:
            if isinstance(e, RunInterrupted):
                raise
            raise cache.interrupted(len(names), e) from None
        finally:
            torch.set_num_threads(threads)


def _run(args: Args, name: str, out: Path, cache: PhaseCache) -> int:
    t_start = time.perf_counter()
    timing: dict[str, float] = {}

    env = gym.make(ENV_ID)
    mdp: DeliveryMDP = env.unwrapped.mdp  # type: ignore[attr-defined]
    env.close()
    evaluator = PolicyEvaluator.from_mdp(mdp)
    board = delivery_task()
    tb = out / "tensorboard"

    # ---------------------------------------------------------------- data
    with _Phase(timing, "data", f"{args.n_pairs} synthetic {args.noise} {args.label_model} preferences"):
        rng = np.random.default_rng(args.seed)
        dataset = make_synthetic_dataset(
            mdp,
            args.n_pairs,
            rng,
            label_model=args.label_model,
            noise=args.noise,
            beta=args.beta,
            length=args.segment_length,
            exclude_absorbing=args.exclude_absorbing,
        )
        dataset.save(out / "dataset.npz")

    # ---------------------------------------------------------------- learning
    learn_info: dict[str, Any] = {}

    def fit(cls: Any, n_steps: int | None, folder: str, **kwargs: Any) -> Callable[[], dict[str, Any]]:
        def phase() -> dict[str, Any]:
            _fresh(tb / folder)
            learner = cls(
                mdp,
                n_steps=n_steps,
                learning_rate=args.learning_rate,
                seed=args.seed,
                device="cpu",
                logger=_logger(tb / folder),
                **kwargs,
            ).learn(dataset)
            result: dict[str, Any] = {"loss": learner.loss(dataset), "accuracy": learner.accuracy(dataset)}
            if cls is AdvantageLearner:
                result["table"] = np.asarray(learner.advantage_table)
            else:
                result["weights"] = np.asarray(learner.weights)
                result["reward_matrix"] = np.asarray(learner.reward_matrix)
            return result

        return phase

    with _Phase(timing, "learn_advantage", "Â* (partial-return form, tabular)", cache):
        fitted = cache.run("learn_advantage", fit(AdvantageLearner, args.advantage_steps, "learn_advantage"))
        advantage = fitted["table"]
        learn_info["advantage"] = {"loss": fitted["loss"], "accuracy": fitted["accuracy"]}
    with _Phase(timing, "learn_regret_reward", f"r̂ with the regret model ({args.regret_method})", cache):
        fitted = cache.run(
            "learn_regret_reward",
            fit(
                ExactRegretLearner if args.regret_method == "exact" else RegretLearner,
                args.reward_steps,
                "learn_regret_reward",
            ),
        )
        regret_w, regret_r = fitted["weights"], fitted["reward_matrix"]
        learn_info["regret_reward"] = {
            "loss": fitted["loss"],
            "accuracy": fitted["accuracy"],
            "weights": regret_w.tolist(),
        }
    with _Phase(timing, "learn_partial_return_reward", "r̂ with the partial-return model", cache):
        fitted = cache.run(
            "learn_partial_return_reward",
            fit(PartialReturnLearner, args.reward_steps, "learn_partial_return"),
        )
        partial_w, partial_r = fitted["weights"], fitted["reward_matrix"]
        learn_info["partial_return_reward"] = {
            "loss": fitted["loss"],
            "accuracy": fitted["accuracy"],
            "weights": partial_w.tolist(),
        }

    # ---------------------------------------------------------------- zero-sample behaviours
    methods: dict[str, dict[str, Any]] = {}
    policies: dict[str, NDArray[np.float64]] = {}
    with _Phase(timing, "planning", "greedy Â* and value iteration on each learned function"):
        shifted = shift_advantage(advantage)
        zero_sample = {
            "greedy_advantage": GreedyAdvantagePolicy(advantage).probabilities,
            "value_iteration_regret_reward": policy_from_reward(mdp, regret_r).probabilities,
            "value_iteration_partial_return_reward": policy_from_reward(mdp, partial_r).probabilities,
            "value_iteration_advantage_as_reward": policy_from_reward(mdp, advantage).probabilities,
            "value_iteration_shifted_advantage": policy_from_reward(mdp, shifted).probabilities,
        }
        for key, pi in zero_sample.items():
            policies[key] = pi
            methods[key] = {
                "scaled_return": evaluator.scaled_return(pi),
                "average_return": evaluator.average_return(pi),
                "env_steps": 0,
                "aac": None,
            }

    # ---------------------------------------------------------------- RL behaviours
    q_tables: dict[str, NDArray[np.float64]] = {}
    rewards: dict[str, LinearFeatureReward | RewardTable | None] = {
        "true_reward": None,
        "regret_reward": LinearFeatureReward(regret_w),
        "advantage_as_reward": RewardTable(advantage),
        "shifted_advantage": RewardTable(shift_advantage(advantage)),
        "true_advantage": RewardTable(np.asarray(evaluator.optimal.advantages)),
    }

    def q_learning(
        key: str, reward: LinearFeatureReward | RewardTable | None
    ) -> Callable[[], dict[str, Any]]:
        def phase() -> dict[str, Any]:
            _fresh(tb / key)
            env = gym.make(ENV_ID)
            if reward is not None:
                env = LearnedRewardWrapper(env, reward)
            model = QLearning(env, seed=args.seed)
            model.set_logger(_logger(tb / key))
            callback = PolicyEvaluationCallback(evaluator, eval_freq=args.eval_freq)
            model.learn(args.rl_steps, callback=callback, progress_bar=args.progress)
            env.close()
            return {**_curve(callback, model.greedy_policy().probabilities), "q_table": model.q_table.copy()}

        return phase

    for key, text, reward in _RL_RUNS:
        if args.rl_steps == 0:
            break
        with _Phase(timing, key, f"Q-learning on {text}, {args.rl_steps} env steps", cache):
            ran = cache.run(key, q_learning(key, rewards[reward]))
            _record_curve(methods, policies, key, ran)
            q_tables[f"q_table_{key}"] = ran["q_table"]

    if args.sb3_algorithm != "none" and args.sb3_steps > 0:
        key = f"{args.sb3_algorithm}_regret_reward"

        def sb3_phase() -> dict[str, Any]:
            _fresh(tb / key)
            _, callback = _train_sb3(args, evaluator, regret_w, tb / key)
            return _curve(callback, callback.policy_table())

        with _Phase(
            timing, key, f"SB3 {args.sb3_algorithm.upper()} on r̂ (regret), {args.sb3_steps} env steps", cache
        ):
            _record_curve(methods, policies, key, cache.run(key, sb3_phase))

    # ---------------------------------------------------------------- artefacts
    with _Phase(timing, "artefacts", f"writing {out}"):
        true = evaluator.optimal
        write_npz(
            out / "tables.npz",
            advantage=advantage,
            shifted_advantage=shifted,
            regret_reward=regret_r,
            regret_weights=regret_w,
            partial_return_reward=partial_r,
            partial_return_weights=partial_w,
            true_reward=np.asarray(mdp.reward_matrix),
            true_weights=np.asarray(mdp.reward_weights),
            true_advantage=np.asarray(true.advantages),
            true_values=np.asarray(true.values),
            **q_tables,
            **{f"policy_{k}": v for k, v in policies.items()},
        )
        _plot_curves(out / "curves.png", methods, args, f"seed {args.seed}")
        _heatmaps(out / "heatmaps.png", mdp, board, evaluator, advantage, regret_w, partial_w, policies)
        results: dict[str, Any] = {
            "name": name,
            "optimal_return": evaluator.optimal_return,
            "random_return": evaluator.random_return,
            "learning": learn_info,
            "max_advantage_mean": float(advantage.max(axis=1)[mdp.initial_state_dist > 0].mean()),
            "methods": methods,
        }
        write_json(out / "results.json", results)
    timing["total"] = round(time.perf_counter() - t_start, 3)
    write_json(out / "timing.json", timing)
    _print_summary(methods, learn_info, results["max_advantage_mean"], out, timing["total"])
    return 0


def _run_seeds(args: Args) -> int:
    """``--seeds``: the single-seed job per seed in ``<out>/seed<k>/``, then the aggregate over seeds."""
    seeds = list(args.seeds or ())
    name = args.name or "main-seeds" + "-".join(str(k) for k in seeds)
    out = Path(args.out) if args.out is not None else Path("runs") / name
    per_seed = len(_phase_names(args))
    t_start = time.perf_counter()
    with run_folder(out, "main") as folder:
        for stale in ("results.json", "timing.json"):
            (out / stale).unlink(missing_ok=True)
        folder.write_config({"name": name, **asdict(args), "out": str(out), "env_id": ENV_ID})
        runs: list[dict[str, Any]] = []
        for i, seed in enumerate(seeds):
            print(f"\n=== seed {seed} ({i + 1} of {len(seeds)}) in {out / f'seed{seed}'}", flush=True)
            try:
                run(replace(args, seed=seed, seeds=None, name=f"{name}-seed{seed}", out=out / f"seed{seed}"))
                runs.append(read_json(out / f"seed{seed}" / "results.json"))
            except KeyboardInterrupt as e:
                done = i * per_seed + (e.done if isinstance(e, RunInterrupted) else 0)
                raise RunInterrupted(
                    done,
                    len(seeds) * per_seed,
                    out,
                    unit="phases",
                    signum=getattr(e, "signum", signal.SIGINT),
                ) from None
        max_adv = seed_band([r["max_advantage_mean"] for r in runs])
        results: dict[str, Any] = {
            "name": name,
            "seeds": seeds,
            "band": BAND_DESCRIPTION,
            "runs": {str(k): f"seed{k}" for k in seeds},
            "optimal_return": runs[0]["optimal_return"],
            "random_return": runs[0]["random_return"],
            "max_advantage_mean": max_adv.mean,
            "max_advantage_mean_band": [max_adv.low, max_adv.high],
            "methods": aggregate_methods([r["methods"] for r in runs]),
        }
        label = f"seeds {', '.join(map(str, seeds))}: mean, shaded 95% t-interval"
        _plot_curves(out / "curves.png", results["methods"], args, label)
        write_json(out / "results.json", results)
        write_json(out / "timing.json", {"total": round(time.perf_counter() - t_start, 3)})
    _print_seed_summary(results["methods"], seeds, out)
    return 0


def _plot_curves(path: Path, methods: dict[str, dict[str, Any]], args: Args, seeds: str) -> None:
    """``curves.png`` from a ``results.json`` methods table; bands where it has them (``--seeds``)."""
    curves, bands = {}, {}
    for key, m in methods.items():
        if "curve" in m:
            curves[LABELS[key]] = (np.asarray(m["curve"]["steps"]), np.asarray(m["curve"]["scaled_return"]))
            if "low" in m["curve"]:
                bands[LABELS[key]] = (np.asarray(m["curve"]["low"]), np.asarray(m["curve"]["high"]))
    level_keys = ("greedy_advantage", "value_iteration_regret_reward")
    plot_learning_curves(
        curves,
        path,
        levels={LABELS[k]: methods[k]["scaled_return"] for k in level_keys},
        bands=bands,
        level_bands={
            LABELS[k]: (methods[k]["scaled_return_band"][0], methods[k]["scaled_return_band"][1])
            for k in level_keys
            if "scaled_return_band" in methods[k]
        },
        band_label="95% Student-t interval of the mean over seeds (curves clipped to [-1, 1] first)",
        finals={
            LABELS[k]: (m["scaled_return"], m.get("scaled_return_band") and tuple(m["scaled_return_band"]))
            for k, m in methods.items()
        },
        title=(
            f"Delivery task: behaviour from Â* and r̂ learned from {args.n_pairs} {args.noise} "
            f"{args.label_model} preferences ({seeds})"
        ),
    )


def _train_sb3(args: Args, evaluator: PolicyEvaluator, weights: NDArray[np.float64], folder: Path):  # type: ignore[no-untyped-def]
    callback = PolicyEvaluationCallback(evaluator, eval_freq=args.eval_freq)
    model = train_sb3(
        args.sb3_algorithm,  # type: ignore[arg-type]
        ENV_ID,
        args.sb3_steps,
        reward=LinearFeatureReward(weights),
        callbacks=[callback],
        seed=args.seed,
        progress_bar=args.progress,
        logger=_logger(folder),
    )
    return model, callback


def _curve(callback: PolicyEvaluationCallback, final_policy: NDArray[np.float64]) -> dict[str, Any]:
    """What an RL phase keeps: its learning curve and final greedy policy."""
    steps, scaled = callback.curve
    return {
        "steps": np.asarray(steps),
        "scaled": np.asarray(scaled),
        "average_returns": np.asarray(callback.average_returns, dtype=np.float64),
        "final_policy": np.asarray(final_policy),
    }


def _fresh(folder: Path) -> None:
    """Remove a phase's old TensorBoard/CSV folder before the phase runs again."""
    if folder.exists():
        shutil.rmtree(folder)


def _record_curve(
    methods: dict[str, dict[str, Any]],
    policies: dict[str, NDArray[np.float64]],
    key: str,
    ran: dict[str, Any],
) -> None:
    steps, scaled = ran["steps"], ran["scaled"]
    policies[key] = ran["final_policy"]
    methods[key] = {
        "scaled_return": float(scaled[-1]),
        "average_return": float(ran["average_returns"][-1]),
        "env_steps": int(steps[-1]),
        "aac": area_above_curve(scaled, steps),
        "best_scaled_return": float(scaled.max()),
        "curve": {"steps": steps.tolist(), "scaled_return": scaled.tolist()},
    }


def _heatmaps(
    path: Path,
    mdp: DeliveryMDP,
    board: Any,
    evaluator: PolicyEvaluator,
    advantage: NDArray[np.float64],
    regret_w: NDArray[np.float64],
    partial_w: NDArray[np.float64],
    policies: dict[str, NDArray[np.float64]],
) -> None:
    houses = board.blocking_mask.ravel()
    starts = mdp.initial_state_dist > 0
    adv_max = np.where(starts, advantage.max(axis=1), np.nan)
    terminal = np.asarray(mdp.terminal_mask)
    greedy_values = np.where(terminal, np.nan, evaluator.values(policies["greedy_advantage"]))
    true_values = np.where(terminal, np.nan, np.asarray(evaluator.optimal.values))
    panels = [
        BoardPanel(
            "true reward for entering each cell",
            _enter_rewards(mdp, mdp.reward_weights),
            cmap="RdBu",
            center=True,
        ),
        BoardPanel(
            "r̂ (regret model) for entering each cell", _enter_rewards(mdp, regret_w), cmap="RdBu", center=True
        ),
        BoardPanel(
            "r̂ (partial-return model) for entering each cell",
            _enter_rewards(mdp, partial_w),
            cmap="RdBu",
            center=True,
        ),
        BoardPanel("true V* and π* (γ = 0.999)", true_values, policy=evaluator.optimal_policy),
        BoardPanel(
            "max_a Â*(s, a) and greedy-Â* arrows", adv_max, policy=policies["greedy_advantage"], cmap="magma"
        ),
        BoardPanel(
            "V of greedy Â* under the true reward", greedy_values, policy=policies["greedy_advantage"]
        ),
    ]
    plot_board_heatmaps(
        panels,
        mdp.shape,
        path,
        cell_labels=board.to_strings(),
        mask=houses,
        no_arrows=terminal,
        title=(
            "Delivery task: true and learned functions (tiles: G goal, S sheep, C coin, R road block, "
            "H house, ~ mud; lower case: on mud)"
        ),
    )


def _print_seed_summary(methods: dict[str, dict[str, Any]], seeds: list[int], out: Path) -> None:
    width = max(len(k) for k in methods)
    print(f"\nover seeds {', '.join(map(str, seeds))}: mean [95% t-interval]")
    print(f"{'method':<{width}}  {'env steps':>9}  {'scaled return':>28}  {'AAC':>6}")
    print("-" * (width + 51))
    for key, m in methods.items():
        low, high = m["scaled_return_band"]
        aac = "-" if m["aac"] is None else f"{m['aac']:.4f}"
        band = f"{m['scaled_return']:.4f} [{low:.4f}, {high:.4f}]"
        print(f"{key:<{width}}  {m['env_steps']:>9}  {band:>28}  {aac:>6}")
    print(f"wrote {out}/ (results.json, curves.png; each seed's full run in seed<k>/)")
    sys.stdout.flush()


def _print_summary(
    methods: dict[str, dict[str, Any]], learn_info: dict[str, Any], max_adv: float, out: Path, total: float
) -> None:
    print()
    print(
        f"learned: Â* loss {learn_info['advantage']['loss']:.4f} (mean max_a Â* over start states {max_adv:.3f}); "
        f"r̂ regret loss {learn_info['regret_reward']['loss']:.4f}; "
        f"r̂ partial return loss {learn_info['partial_return_reward']['loss']:.4f}"
    )
    width = max(len(k) for k in methods)
    print(f"{'method':<{width}}  {'env steps':>9}  {'scaled return':>13}  {'AAC':>6}")
    print("-" * (width + 36))
    for key, m in methods.items():
        aac = "-" if m["aac"] is None else f"{m['aac']:.4f}"
        print(f"{key:<{width}}  {m['env_steps']:>9}  {m['scaled_return']:>13.4f}  {aac:>6}")
    print(
        "\nscaled return: 1 optimal, 0 uniform random (final greedy policy). AAC: area above the curve, 0 best."
    )
    print(f"wrote {out}/ (results.json, curves.png, heatmaps.png, tables.npz, tensorboard/) in {total:.1f} s")
    sys.stdout.flush()
