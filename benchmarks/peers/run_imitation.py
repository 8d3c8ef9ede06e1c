#!/usr/bin/env python
"""imitation's ``PreferenceComparisons`` on a classic-control env, partial-return and regret teachers.

Runs in imitation's venv (``benchmarks/peers/setup_imitation_venv.sh``), never the project's::

    /work/venv-imitation/bin/python benchmarks/peers/run_imitation.py --env CartPole-v1 \\
        --oracle /work/peers-out/oracles/CartPole-v1 --queries 400 --seeds 0 1 2 \\
        --timesteps 40000 --out /work/peers-out/imitation_CartPole-v1.json

Methods (``--methods``), each one ``PreferenceComparisons`` run per seed with imitation's own
``RandomFragmenter``, ``BasicRewardTrainer`` (via its default ``_make_reward_trainer`` path:
``PreferenceModel`` + ``CrossEntropyRewardLoss``), ``AgentTrainer`` around an SB3 ``PPO`` and its
query schedule (``--schedule``, default imitation's ``hyperbolic``); only the gatherer differs:

* ``imitation_partial_return``: imitation's ``SyntheticGatherer`` with ``temperature=0`` (noiseless:
  the fragment with the larger sum of true rewards; ties 0.5);
* ``imitation_partial_return_boltzmann``: ``SyntheticGatherer(temperature=1/β, sample=True)``;
* ``imitation_regret``: :class:`RegretGatherer` (this file), noiseless: the fragment with the larger
  ``Σ_t A*(s_t, a_t)`` (smaller regret), ``A*(s, a) = Q(s, a) − max_a' Q(s, a')`` of the oracle
  (``--oracle``, a folder from ``train_oracles.py``, read by :mod:`oracle`); ties 0.5;
* ``imitation_regret_boltzmann``: ``P(σ1 ≻ σ2) = logistic(β (Σ A*(σ1) − Σ A*(σ2)))``, Bernoulli-sampled.

The reward net is imitation's ``BasicRewardNet`` (state + action, 32×32, ``RunningNorm`` input
normalisation as in imitation's examples). The learning curve: after every iteration the agent's
deterministic policy is evaluated on the **true** reward over ``--eval-episodes`` episodes (reset
seeds ``10_000 + i``); ``queries_used`` is the number of pairs labelled so far (counted in the
gatherer, with the fraction answered 0.5, ``tie_fraction_per_seed``). Seeds give the same schedule,
so the curve is the mean over seeds at each point.

"Queries to 90 %": the first ``queries_used`` at which the agent's true return reaches
``R_random + 0.9 (R_oracle − R_random)`` (the oracle's and a uniform-random policy's mean returns on
the same evaluation seeds; for CartPole this is ≈ 0.9 × R_oracle, and it stays meaningful for
Acrobot's negative returns), per seed (``null`` where never reached).

CartPole-v1 and Acrobot-v1 end episodes at different lengths, so ``allow_variable_horizon=True`` is
needed (imitation warns that termination then leaks reward information; imitation's own benchmarks
use the fixed-horizon ``seals`` variants, which are not the envs of this comparison).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("TQDM_DISABLE", "1")

import gymnasium as gym
import numpy as np
import torch
from imitation.algorithms import preference_comparisons as pc
from imitation.rewards.reward_nets import BasicRewardNet
from imitation.util import logger as imit_logger
from imitation.util import util as imit_util
from imitation.util.networks import RunningNorm
from stable_baselines3 import PPO

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle import QOracle, load_oracle

METHODS = (
    "imitation_partial_return",
    "imitation_partial_return_boltzmann",
    "imitation_regret",
    "imitation_regret_boltzmann",
)


class CountingSyntheticGatherer(pc.SyntheticGatherer):
    """imitation's ``SyntheticGatherer`` that also counts the pairs it labelled."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.n_labelled = self.n_ties = 0

    def __call__(self, fragment_pairs: Sequence[Any]) -> np.ndarray:
        labels = super().__call__(fragment_pairs)
        self.n_labelled += len(fragment_pairs)
        self.n_ties += int(np.sum(labels == 0.5))
        return labels


class RegretGatherer(pc.PreferenceGatherer):
    """Regret-model synthetic preferences from an advantage oracle (thesis Eqs. 5–6).

    A fragment's score is ``Σ_t A*(s_t, a_t)`` (= −regret); noiseless (``beta=None``): 1, 0 or 0.5 by
    the sign of the score difference; else Bernoulli of ``logistic(β Δ)`` drawn from ``rng``.
    """

    def __init__(
        self,
        oracle: QOracle,
        beta: float | None = None,
        rng: np.random.Generator | None = None,
        custom_logger: imit_logger.HierarchicalLogger | None = None,
    ) -> None:
        super().__init__(rng=rng, custom_logger=custom_logger)
        if beta is not None and not (beta > 0 and math.isfinite(beta)):
            raise ValueError(f"RegretGatherer: beta must be a positive number or None, got {beta!r}")
        if beta is not None and rng is None:
            raise ValueError("RegretGatherer: a Boltzmann teacher (beta set) needs an rng")
        self.oracle, self.beta, self.rng = oracle, beta, rng
        self.n_labelled = self.n_ties = 0

    def score(self, fragment: Any) -> float:
        adv = self.oracle.advantages(np.asarray(fragment.obs[:-1]))
        return float(adv[np.arange(len(fragment.acts)), np.asarray(fragment.acts, dtype=np.int64)].sum())

    def __call__(self, fragment_pairs: Sequence[Any]) -> np.ndarray:
        self.n_labelled += len(fragment_pairs)
        diff = np.array([self.score(f1) - self.score(f2) for f1, f2 in fragment_pairs], dtype=np.float64)
        if self.beta is None:
            labels = ((np.sign(diff) + 1) / 2).astype(np.float32)
            self.n_ties += int(np.sum(labels == 0.5))
            return labels
        p = 1.0 / (1.0 + np.exp(-np.clip(self.beta * diff, -50, 50)))
        assert self.rng is not None
        return self.rng.binomial(n=1, p=p).astype(np.float32)


def rollout_returns(env_id: str, act: Any, episodes: int, seed0: int) -> list[float]:
    """True returns of ``act(obs) -> action`` over ``episodes`` episodes (reset seeds ``seed0 + i``)."""
    env = gym.make(env_id)
    out = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            total += float(r)
            done = term or trunc
        out.append(total)
    return out


def make_gatherer(method: str, oracle: QOracle | None, beta: float, rng: np.random.Generator) -> Any:
    quiet = imit_logger.configure(format_strs=[])
    if method == "imitation_partial_return":
        return CountingSyntheticGatherer(temperature=0, sample=False, custom_logger=quiet)
    if method == "imitation_partial_return_boltzmann":
        return CountingSyntheticGatherer(temperature=1.0 / beta, sample=True, rng=rng, custom_logger=quiet)
    assert oracle is not None
    return RegretGatherer(oracle, beta if method.endswith("boltzmann") else None, rng, custom_logger=quiet)


def run_one(args: argparse.Namespace, method: str, seed: int, oracle: QOracle | None) -> dict[str, Any]:
    """One ``PreferenceComparisons.train`` run; returns its curve and wall time."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    venv = imit_util.make_vec_env(args.env, rng=rng, n_envs=args.n_envs)
    net = BasicRewardNet(venv.observation_space, venv.action_space, normalize_input_layer=RunningNorm)
    quiet = imit_logger.configure(format_strs=[])
    agent = PPO(
        "MlpPolicy", venv, seed=seed, device="cpu", verbose=0, n_steps=args.ppo_n_steps,
        batch_size=args.ppo_batch_size, n_epochs=args.ppo_n_epochs, gamma=args.ppo_gamma,
        gae_lambda=args.ppo_gae_lambda, ent_coef=args.ppo_ent_coef, learning_rate=args.ppo_lr,
    )  # fmt: skip
    generator = pc.AgentTrainer(
        algorithm=agent, reward_fn=net, venv=venv, exploration_frac=args.exploration_frac, rng=rng,
        custom_logger=quiet,
    )  # fmt: skip
    gatherer = make_gatherer(method, oracle, args.beta, rng)
    trainer = pc.PreferenceComparisons(
        generator,
        net,
        num_iterations=args.iterations,
        fragmenter=pc.RandomFragmenter(rng=rng, warning_threshold=0, custom_logger=quiet),
        preference_gatherer=gatherer,
        reward_trainer=pc.BasicRewardTrainer(
            pc.PreferenceModel(net),
            pc.CrossEntropyRewardLoss(),
            rng=rng,
            epochs=args.reward_epochs,
            custom_logger=quiet,
        ),
        fragment_length=args.fragment_length,
        transition_oversampling=args.transition_oversampling,
        initial_comparison_frac=args.initial_comparison_frac,
        allow_variable_horizon=True,
        query_schedule=args.schedule,
        custom_logger=quiet,
    )
    curve: list[list[float]] = []

    def evaluate(_iteration: int) -> None:
        def act(obs: np.ndarray) -> int:
            return int(agent.predict(obs, deterministic=True)[0])

        returns = rollout_returns(args.env, act, args.eval_episodes, 10_000)
        curve.append([gatherer.n_labelled, float(np.mean(returns))])

    start = time.perf_counter()
    trainer.train(total_timesteps=args.timesteps, total_comparisons=args.queries, callback=evaluate)
    wall = time.perf_counter() - start
    return {
        "seed": seed,
        "wall_seconds": wall,
        "curve": curve,
        "n_labelled": gatherer.n_labelled,
        "tie_fraction": gatherer.n_ties / max(gatherer.n_labelled, 1),
    }


def first_reaching(curve: list[list[float]], threshold: float) -> int | None:
    for q, r in curve:
        if r >= threshold:
            return int(q)
    return None


def summarise(runs: list[dict[str, Any]], threshold: float) -> dict[str, Any]:
    qs = [q for q, _ in runs[0]["curve"]]
    for run in runs[1:]:
        if [q for q, _ in run["curve"]] != qs:
            raise RuntimeError("seeds used different query schedules; cannot average their curves")
    returns = np.array([[r for _, r in run["curve"]] for run in runs])
    finals = returns[:, -1]
    to90 = [first_reaching(run["curve"], threshold) for run in runs]
    return {
        "true_return": float(finals.mean()),
        "true_return_std": float(finals.std()),
        "curve": [[int(q), float(m)] for q, m in zip(qs, returns.mean(axis=0))],
        "curve_std": [float(s) for s in returns.std(axis=0)],
        "wall_seconds": float(np.mean([run["wall_seconds"] for run in runs])),
        "wall_seconds_per_seed": [round(run["wall_seconds"], 2) for run in runs],
        "queries_to_90": to90,
        "seeds": [run["seed"] for run in runs],
        "per_seed_final_return": [float(x) for x in finals],
        "tie_fraction_per_seed": [run["tie_fraction"] for run in runs],
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--oracle", type=Path, required=True, help="oracle folder (train_oracles.py)")
    p.add_argument("--methods", nargs="+", default=["imitation_partial_return", "imitation_regret"])
    p.add_argument("--queries", type=int, default=400, help="total comparisons (query budget)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--timesteps", type=int, default=40_000, help="agent (PPO) steps in all")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--fragment-length", type=int, default=3, help="L (the project's default segment length)")
    p.add_argument("--beta", type=float, default=1.0, help="Boltzmann β of the *_boltzmann teachers")
    p.add_argument(
        "--schedule", default="hyperbolic", choices=["constant", "hyperbolic", "inverse_quadratic"]
    )
    p.add_argument("--initial-comparison-frac", type=float, default=0.1)
    p.add_argument("--transition-oversampling", type=float, default=1.0)
    p.add_argument("--exploration-frac", type=float, default=0.05)
    p.add_argument("--reward-epochs", type=int, default=3)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--n-envs", type=int, default=8)
    p.add_argument("--ppo-n-steps", type=int, default=32)
    p.add_argument("--ppo-batch-size", type=int, default=256)
    p.add_argument("--ppo-n-epochs", type=int, default=20)
    p.add_argument("--ppo-gamma", type=float, default=0.98)
    p.add_argument("--ppo-gae-lambda", type=float, default=0.8)
    p.add_argument("--ppo-ent-coef", type=float, default=0.0)
    p.add_argument("--ppo-lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--out", type=Path, required=True, help="results JSON (written atomically)")
    return p.parse_args(argv)


def check_args(args: argparse.Namespace) -> str | None:
    """The first problem with the flags, as one line; ``None`` if they are fine."""
    bad = [m for m in args.methods if m not in METHODS]
    if bad:
        return f"--methods: unknown {bad}; expected some of {list(METHODS)}"
    for name in (
        "queries",
        "timesteps",
        "iterations",
        "fragment_length",
        "eval_episodes",
        "n_envs",
        "threads",
    ):
        if getattr(args, name) < 1:
            return f"--{name.replace('_', '-')}: {getattr(args, name)}; expected a positive integer"
    if not (args.beta > 0 and math.isfinite(args.beta)):
        return f"--beta: {args.beta}; expected a positive number"
    if len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
        return f"--seeds: {args.seeds}; expected distinct non-negative integers"
    return None


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    problem = check_args(args)
    if problem is None:
        try:
            oracle = load_oracle(args.oracle)
        except ValueError as e:
            problem = f"--oracle: {e}"
        else:
            if oracle.info.get("env_id") != args.env:
                problem = f"--oracle: {args.oracle} is an oracle for {oracle.info.get('env_id')!r}, not {args.env!r}"
    if problem is not None:
        print(f"run_imitation: {problem}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    oracle_returns = rollout_returns(
        args.env, lambda o: int(oracle.greedy(o[None])[0]), args.eval_episodes, 10_000
    )
    space = gym.make(args.env).action_space
    space.seed(12345)
    random_returns = rollout_returns(args.env, lambda _o: int(space.sample()), args.eval_episodes, 10_000)
    r_oracle, r_random = float(np.mean(oracle_returns)), float(np.mean(random_returns))
    threshold = r_random + 0.9 * (r_oracle - r_random)
    load0 = os.getloadavg()
    methods = {}
    for method in args.methods:
        runs = []
        for seed in args.seeds:
            run = run_one(args, method, seed, oracle)
            runs.append(run)
            print(
                f"{method} seed {seed}: final true return {run['curve'][-1][1]:.1f} after {run['n_labelled']} "
                f"queries, {run['wall_seconds']:.0f} s (load {os.getloadavg()[0]:.1f})",
                flush=True,
            )
        methods[method] = summarise(runs, threshold)
    import imitation
    import stable_baselines3

    results = {
        "env": args.env,
        "queries": args.queries,
        "methods": methods,
        "library": "imitation",
        "oracle_return": r_oracle,
        "oracle_return_train_eval": oracle.info.get("mean_return"),
        "random_return": r_random,
        "threshold_90": threshold,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "load_before": load0,
        "load_after": os.getloadavg(),
        "versions": {
            "python": platform.python_version(),
            "imitation": imitation.__version__,
            "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gym.__version__,
            "torch": torch.__version__,
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(f"oracle {r_oracle:.1f}, random {r_random:.1f}, 90% threshold {threshold:.1f} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
