"""``python train.py neural --env ID --out DIR --seed N``: preferences from rollouts of any Gymnasium env
with discrete actions, neural learners, and greedy Â* vs PPO on r̂ (partial return, regret) vs PPO on
the true reward vs random, all scored under the true reward (:mod:`rlhf.experiments.neural`).

Outputs in ``--out``: ``config.json``, ``results.json`` (``{"env", "teacher", "n_pairs", "methods":
{name: {"true_return", "true_return_std", "scaled_return"}}}``), ``details.json`` (per seed, the
learners' fit and speed, the oracle's return), ``curves.png`` (PPO's true return, mean ± std over
seeds), ``tb/`` (TensorBoard: PPO's logs and ``eval/true_return``), ``models/seed{N}/advantage`` and
``models/seed{N}/regret`` (the fitted learners: Â* and the regret model's r̂, for
``rlhf.learners.neural.NeuralLearner.load``), and ``oracle/`` (the cached DQN oracle, where one is
trained).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rlhf.experiments.neural import METHODS, NeuralConfig, check_oracle, make_env, run_comparison
from rlhf.experiments.runner import check_run_folder, run_folder
from rlhf.io import loads_json

QUICK = {
    "n_pairs": 200,
    "n_epochs": 10,
    "ppo_timesteps": 128,
    "eval_every": 64,
    "eval_episodes": 2,
    "oracle_timesteps": 1000,
}
QUICK_MAX_EPISODE_STEPS = 40
"""--quick bounds episodes (gym.make's max_episode_steps) so evaluations stay short."""


@dataclass
class Args:
    """Greedy Â* vs PPO on learned rewards vs PPO on the true reward, on any discrete-action env."""

    env: str
    """A registered Gymnasium id with discrete actions (delivery_env/Delivery-v0, CartPole-v1, ...)."""
    out: Path
    """Run folder."""
    seed: int = 0
    """The seed (ignored when --seeds is given)."""
    seeds: tuple[int, ...] = ()
    """Several seeds (results are means and standard deviations over them)."""
    quick: bool = False
    """A small, fast version for tests: 200 pairs, 10 epochs, 128 PPO steps, 2 evaluation episodes of at
    most 40 steps, a 1000-step DQN oracle."""
    teacher: Literal["regret", "partial_return"] = "regret"
    """Synthetic teacher: regret (needs an advantage oracle) or partial return (the env's reward)."""
    oracle: Literal["auto", "tabular", "dqn", "cached"] = "auto"
    """Advantage oracle of the regret teacher: exact (tabular MDPs), a DQN trained once on the true
    reward, a cached DQN in --oracle-dir, or auto (tabular where possible, else dqn)."""
    oracle_dir: Path | None = None
    """Where the DQN oracle is cached (default: OUT/oracle)."""
    oracle_timesteps: int | None = None
    """DQN training steps (default: the zoo's for known ids)."""
    noise: Literal["noiseless", "stochastic"] = "noiseless"
    """Label noise of the teacher."""
    n_pairs: int = 5000
    """Preference pairs asked (same-start pairs where the env allows it)."""
    segment_policy: Literal["random", "oracle"] = "random"
    """Whose rollouts the segments are cut from: uniformly random actions, or the DQN oracle's greedy
    actions with --segment-epsilon random ones mixed in (random rollouts of CartPole stay near the start)."""
    segment_epsilon: float = 0.5
    """With --segment-policy oracle: the probability of a uniformly random action at each step."""
    gamma: float | None = None
    """Discount of the oracle's A*, the regret model and exact evaluation (default 0.999 for delivery
    envs, 0.99 otherwise)."""
    n_epochs: int = 200
    """Most epochs of the neural learners (early stopping on a 10 % held-out split)."""
    learning_rate: float = 1e-3
    """Adam step size of the neural learners."""
    fourier_features: int | None = None
    """Fixed Fourier features sin/cos(π k x), k ≤ F, of Box observations (default 8 for delivery envs,
    whose coordinates lie in [0, 1]; 0 otherwise)."""
    ppo_timesteps: int = 100_000
    """PPO steps per run."""
    eval_every: int = 10_000
    """PPO steps between true-return evaluations (the learning curves)."""
    eval_episodes: int = 20
    """Episodes per evaluation."""
    env_kwargs: str = ""
    """JSON object of gym.make keyword arguments (default for delivery envs: {"observation": "coordinates"})."""
    device: str = "cpu"
    """torch device of the learners and PPO ("auto": CUDA if available)."""


def _env_kwargs(args: Args) -> dict[str, Any]:
    kwargs: Any = {"observation": "coordinates"} if args.env.startswith("delivery_env/") else {}
    if args.env_kwargs:
        kwargs = loads_json(args.env_kwargs.encode(), "--env-kwargs")
        if not isinstance(kwargs, dict):
            raise ValueError(f"--env-kwargs: expected a JSON object, got {args.env_kwargs!r}")
    if args.quick:
        kwargs.setdefault("max_episode_steps", QUICK_MAX_EPISODE_STEPS)
    return dict(kwargs)


def build_config(args: Args) -> NeuralConfig:
    """The experiment's settings from the flags (``--quick`` overrides the sizes)."""
    namespace = args.env.split("/", 1)[0] if "/" in args.env else None
    if namespace == "delivery_env":
        importlib.import_module("delivery_env")  # registers the delivery envs
    sizes: dict[str, Any] = {
        "n_pairs": args.n_pairs,
        "n_epochs": args.n_epochs,
        "ppo_timesteps": args.ppo_timesteps,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "oracle_timesteps": args.oracle_timesteps,
    }
    for name, value in sizes.items():
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')}: expected >= 1, got {value}")
    if args.quick:
        sizes.update(QUICK)
    gamma = args.gamma if args.gamma is not None else (0.999 if namespace == "delivery_env" else 0.99)
    fourier = args.fourier_features
    if fourier is None:
        fourier = 8 if namespace == "delivery_env" else 0
    if fourier < 0 or not args.learning_rate > 0:
        raise ValueError("--fourier-features must be >= 0 and --learning-rate > 0")
    return NeuralConfig(
        env_id=args.env,
        fourier_features=fourier,
        learning_rate=args.learning_rate,
        n_envs=2 if args.quick else 4,
        env_kwargs=_env_kwargs(args),
        teacher=args.teacher,
        oracle=args.oracle,
        oracle_dir=None if args.oracle_dir is None else str(args.oracle_dir),
        noise=args.noise,
        segment_policy=args.segment_policy,
        segment_epsilon=args.segment_epsilon if args.segment_policy == "oracle" else 0.0,
        gamma=gamma,
        device=args.device,
        **sizes,
    )


def run(args: Args) -> int:
    check_run_folder(args.out, "neural")  # another command's folder: refused before any work
    config = build_config(args)
    seeds = tuple(args.seeds) if args.seeds else (args.seed,)
    env = make_env(config)  # bad env, spaces or oracle: one line before the run folder is touched
    check_oracle(config, env, args.out)
    env.close()
    with run_folder(args.out, "neural") as folder:
        folder.write_config({**config.as_dict(), "seeds": list(seeds), "quick": args.quick})
        summary = run_comparison(config, seeds, folder.path, progress=lambda m: print(m, flush=True))
    print(f"{summary['env']}, {summary['teacher']} teacher, {summary['n_pairs']} pairs, seeds {list(seeds)}:")
    for name in METHODS:
        m = summary["methods"][name]
        scaled = "" if m["scaled_return"] is None else f"  scaled {m['scaled_return']:.3f}"
        print(f"  {name:<20} true return {m['true_return']:9.2f} ± {m['true_return_std']:.2f}{scaled}")
    print(f"wrote {args.out / 'results.json'}, curves.png, details.json, tb/, models/")
    return 0
