"""The neural comparison of issue 10: greedy Â* vs PPO on r̂ (partial return, regret) vs PPO on the true
reward vs random, on any Gymnasium env with discrete actions (thesis §7's recommendation, beyond tables).

Per seed: segments from rollouts of a uniformly random policy (:func:`rlhf.rollouts.collect_pairs`),
labels from a synthetic teacher (:mod:`rlhf.teachers`: regret from an advantage oracle, exact where the
env is a known tabular MDP, else an SB3 DQN trained once on the true reward; or partial return), then

* ``greedy_advantage`` — :class:`~rlhf.learners.neural.NeuralAdvantageLearner`'s ``argmax_a Â*(o, a)``, no RL;
* ``ppo_partial_return`` — PPO on the partial-return model's r̂ (the same fitted network: fitted to regret
  labels it *is* Â*, so this is "Â* mistaken for a reward");
* ``ppo_regret`` — PPO on :class:`~rlhf.learners.neural.NeuralRegretLearner`'s r̂;
* ``ppo_true_reward`` — PPO on the env's reward (what RL reaches without preferences);
* ``random`` — uniformly random actions.

Every method is scored under the **true** reward: mean episode return over ``eval_episodes`` episodes
(and the scaled return of SPEC §5 where the env gives exact evaluation, by projecting the policy onto its
tabular states). PPO's learning curves are evaluated under the true reward every ``eval_every`` steps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from rlhf.evaluation import PolicyEvaluator
from rlhf.learners.neural import NeuralAdvantageLearner, NeuralRegretLearner, discrete_actions
from rlhf.models.rollout_batch import ObservationEncoder
from rlhf.rollouts import TabularObservations, collect_pairs, projected_scaled_return
from rlhf.teachers import (
    AdvantageOracle,
    DQNAdvantageOracle,
    PartialReturnTeacher,
    RegretTeacher,
    TabularAdvantageOracle,
    label_pairs,
    train_dqn_oracle,
)
from rlhf.types import RewardMatrix, RewardMDP, TabularMDP
from rlhf.wrappers import ActionValueReward, LearnedRewardVecEnv

__all__ = [
    "METHODS",
    "MODELS_FOLDER",
    "PPO_METHODS",
    "NeuralConfig",
    "Oracle",
    "RandomPolicy",
    "check_oracle",
    "curve_bands",
    "make_env",
    "make_oracle",
    "plot_curves",
    "run_comparison",
    "run_seed",
    "summarize",
]

METHODS: tuple[str, ...] = (
    "greedy_advantage",
    "ppo_partial_return",
    "ppo_regret",
    "ppo_true_reward",
    "random",
)
PPO_METHODS: tuple[str, ...] = ("ppo_partial_return", "ppo_regret", "ppo_true_reward")
MODELS_FOLDER = "models"
"""``OUT/models/seed{N}/{advantage,regret}``: the fitted learners (``NeuralLearner.load``)."""
OracleKind = Literal["auto", "tabular", "dqn", "cached"]


@dataclass(frozen=True)
class NeuralConfig:
    """One comparison's settings (JSON-able through :meth:`as_dict`)."""

    env_id: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of ``gym.make`` (``max_episode_steps`` included, e.g. to bound evaluation)."""
    teacher: Literal["regret", "partial_return"] = "regret"
    oracle: OracleKind = "auto"
    oracle_dir: str | None = None
    oracle_timesteps: int | None = None
    noise: Literal["noiseless", "stochastic"] = "noiseless"
    n_pairs: int = 5000
    gamma: float = 0.99
    hidden_sizes: tuple[int, ...] = (64, 64)
    fourier_features: int = 0
    learning_rate: float = 1e-3
    n_epochs: int = 200
    batch_size: int = 256
    ppo_timesteps: int = 100_000
    n_envs: int = 4
    eval_every: int = 10_000
    eval_episodes: int = 20
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in (
            "n_pairs",
            "n_epochs",
            "batch_size",
            "ppo_timesteps",
            "n_envs",
            "eval_every",
            "eval_episodes",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"--{name.replace('_', '-')}: expected >= 1, got {getattr(self, name)}")
        if self.teacher not in ("regret", "partial_return"):
            raise ValueError(f"--teacher: expected regret or partial_return, got {self.teacher!r}")
        if self.oracle not in ("auto", "tabular", "dqn", "cached"):
            raise ValueError(f"--oracle: expected auto, tabular, dqn or cached, got {self.oracle!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"--gamma: expected 0 < gamma <= 1, got {self.gamma}")

    def as_dict(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["env_kwargs"], out["hidden_sizes"] = dict(self.env_kwargs), list(self.hidden_sizes)
        return out


def make_env(config: NeuralConfig) -> gym.Env[Any, Any]:
    """``gym.make(env_id, **env_kwargs)``, checked for what the comparison needs.

    Raises:
        ValueError: an unknown id, continuous actions (greedy Â* needs one head per action), or an
            observation space the models cannot take.
    """
    try:
        env = gym.make(config.env_id, **dict(config.env_kwargs))
    except gym.error.Error as e:
        raise ValueError(f"--env {config.env_id}: {str(e).splitlines()[0]}") from None
    discrete_actions(env.action_space, f"--env {config.env_id}")
    try:
        ObservationEncoder.from_space(env.observation_space)
    except ValueError as e:
        raise ValueError(f"--env {config.env_id}: {e}") from None
    return env


def _tabular(env: gym.Env[Any, Any]) -> bool:
    base = env.unwrapped
    return (
        isinstance(base, TabularMDP)
        and isinstance(base, RewardMatrix)
        and isinstance(base, TabularObservations)
    )


@dataclass(frozen=True)
class Oracle:
    """The advantage oracle of the regret teacher and its own (ceiling) return."""

    oracle: AdvantageOracle | None
    kind: str
    mean_return: float | None
    """The oracle's greedy return under the true reward (None when there is no oracle)."""


def check_oracle(config: NeuralConfig, env: gym.Env[Any, Any], out_dir: Path) -> str:
    """The oracle kind ``config`` resolves to on ``env`` (``"tabular"``, ``"dqn"``, ``"cached"`` or
    ``"none"``), checked before anything is trained or written.

    Raises:
        ValueError: ``--oracle tabular`` on an env without a tabular MDP, ``--oracle cached`` without a
            trained oracle in its folder.
    """
    kind: str = config.oracle
    tabular = _tabular(env)
    if kind == "tabular" and not tabular:
        raise ValueError(
            f"--oracle tabular: {config.env_id} has no tabular MDP (reward_matrix, transitions, "
            "state_observations) for exact A*; use --oracle dqn (an SB3 DQN trained once on the true "
            "reward) or --teacher partial_return"
        )
    if kind == "auto":
        kind = "tabular" if tabular else ("dqn" if config.teacher == "regret" else "none")
    if kind == "cached" and not (_oracle_folder(config, out_dir) / "config.json").exists():
        raise ValueError(
            f"--oracle cached: no trained oracle in {_oracle_folder(config, out_dir)} (config.json missing); "
            "train one with --oracle dqn (and --oracle-dir to keep it)"
        )
    return kind


def _oracle_folder(config: NeuralConfig, out_dir: Path) -> Path:
    return Path(config.oracle_dir) if config.oracle_dir else out_dir / "oracle"


def make_oracle(config: NeuralConfig, env: gym.Env[Any, Any], out_dir: Path) -> Oracle:
    """The oracle ``config`` asks for (:func:`check_oracle`); a DQN one is trained once and cached."""
    kind = check_oracle(config, env, out_dir)
    if kind == "tabular":
        base = cast("RewardMDP", env.unwrapped)
        oracle = TabularAdvantageOracle.from_mdp(base, gamma=config.gamma)
        ev = PolicyEvaluator.from_mdp(base, gamma=config.gamma)
        return Oracle(oracle, "tabular", float(ev.optimal_return))
    if kind == "none":
        return Oracle(None, "none", None)
    folder = _oracle_folder(config, out_dir)
    if kind == "cached":
        dqn = DQNAdvantageOracle.load(folder, device=config.device)
    else:
        dqn = train_dqn_oracle(
            config.env_id,
            folder,
            seed=0,
            total_timesteps=config.oracle_timesteps,
            env_kwargs=dict(config.env_kwargs),
            device=config.device,
        )
    return Oracle(dqn, "dqn", dqn.mean_return)


class RandomPolicy:
    """Uniformly random actions from a seeded generator (SB3's ``predict`` contract)."""

    def __init__(self, n_actions: int, seed: int) -> None:
        self.n_actions, self.rng = n_actions, np.random.default_rng(seed)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[NDArray[np.int64], Any]:
        n = np.asarray(observation).shape[0]
        return np.asarray(self.rng.integers(0, self.n_actions, size=n), dtype=np.int64), state


class TrueReturnCurve(BaseCallback):
    """Every ``every`` steps, the model's mean true return over ``episodes`` episodes of ``eval_env``."""

    def __init__(self, eval_env: Any, every: int, episodes: int) -> None:
        super().__init__()
        self.eval_env, self.every, self.episodes = eval_env, every, episodes
        self.points: list[tuple[int, float]] = []
        self._next = 0

    def _evaluate(self) -> None:
        result = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.episodes, deterministic=True)
        mean = float(cast("tuple[float, float]", result)[0])
        self.points.append((int(self.num_timesteps), mean))
        self.logger.record("eval/true_return", mean)
        self.logger.dump(self.num_timesteps)

    def _on_training_start(self) -> None:
        self._evaluate()
        self._next = self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._evaluate()
            self._next += self.every
        return True


def _eval_env(config: NeuralConfig, seed: int) -> Any:
    return make_vec_env(config.env_id, n_envs=1, seed=seed, env_kwargs=dict(config.env_kwargs))


def _score(
    policy: Any, config: NeuralConfig, env: gym.Env[Any, Any], seed: int, exact: PolicyEvaluator | None
) -> dict[str, Any]:
    returns, _ = evaluate_policy(
        policy,
        _eval_env(config, seed),
        n_eval_episodes=config.eval_episodes,
        deterministic=True,
        return_episode_rewards=True,
    )
    scaled = None
    if exact is not None:
        scaled = float(projected_scaled_return(policy, env, gamma=config.gamma, evaluator=exact))
    return {"true_return": float(np.mean(returns)), "scaled_return": scaled}


def _ppo(
    config: NeuralConfig, seed: int, reward: ActionValueReward | None, log_dir: Path
) -> tuple[Any, list[tuple[int, float]]]:
    from stable_baselines3 import PPO

    venv = make_vec_env(config.env_id, n_envs=config.n_envs, seed=seed, env_kwargs=dict(config.env_kwargs))
    if reward is not None:
        venv = LearnedRewardVecEnv(venv, reward, normalize=True)
    n_steps = max(16, min(2048, config.ppo_timesteps // config.n_envs))
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=n_steps,
        batch_size=min(64, n_steps * config.n_envs),
        seed=seed,
        device=config.device,
    )
    model.set_logger(configure(str(log_dir), ["csv", "tensorboard"]))
    curve = TrueReturnCurve(_eval_env(config, seed + 10_000), config.eval_every, config.eval_episodes)
    model.learn(total_timesteps=config.ppo_timesteps, callback=curve)
    return model, curve.points


def run_seed(
    config: NeuralConfig,
    seed: int,
    oracle: Oracle,
    out_dir: Path,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """One seed of the comparison: ``{"methods": {name: {"true_return", "scaled_return"}}, "curves":
    {ppo method: [(timesteps, true return), ...]}, "learners": {...}}``."""
    env = make_env(config)
    exact = (
        PolicyEvaluator.from_mdp(cast("RewardMDP", env.unwrapped), gamma=config.gamma)
        if _tabular(env)
        else None
    )
    rng = np.random.default_rng(seed)
    first, second = collect_pairs(env, None, config.n_pairs, rng)
    if config.teacher == "regret":
        if oracle.oracle is None:
            raise ValueError("--teacher regret needs an advantage oracle (--oracle tabular, dqn or cached)")
        teacher: Any = RegretTeacher(oracle=oracle.oracle, noise=config.noise)
    else:
        teacher = PartialReturnTeacher(noise=config.noise)
    prefs = label_pairs(first, second, teacher, np.random.default_rng(seed + 1))
    progress(f"seed {seed}: {len(prefs)} labelled pairs")
    kw: dict[str, Any] = {
        "hidden_sizes": config.hidden_sizes,
        "fourier_features": config.fourier_features,
        "learning_rate": config.learning_rate,
        "n_epochs": config.n_epochs,
        "batch_size": config.batch_size,
        "seed": seed,
        "device": config.device,
    }
    advantage = NeuralAdvantageLearner(env.observation_space, env.action_space, **kw).learn(prefs)
    regret = NeuralRegretLearner(env.observation_space, env.action_space, gamma=config.gamma, **kw).learn(
        prefs
    )
    models = {"advantage": advantage, "regret": regret}
    learners = {
        name: {
            "saved": str(lr.save(out_dir / MODELS_FOLDER / f"seed{seed}" / name).relative_to(out_dir)),
            "epochs": lr.epochs_done_,
            "best_epoch": lr.best_epoch_,
            "val_loss": lr.best_val_loss_,
            "train_seconds": round(lr.train_time_, 3),
            "pair_epochs_per_second": round(lr.pair_epochs_per_second_, 1),
        }
        for name, lr in models.items()
    }
    progress(f"seed {seed}: learners fitted")
    methods: dict[str, dict[str, Any]] = {
        "greedy_advantage": _score(advantage.greedy_policy(), config, env, seed, exact)
    }
    rewards = {
        "ppo_partial_return": ActionValueReward(advantage),
        "ppo_regret": ActionValueReward(regret),
        "ppo_true_reward": None,
    }
    curves: dict[str, list[tuple[int, float]]] = {}
    for name, reward in rewards.items():
        model, curves[name] = _ppo(config, seed, reward, out_dir / "tb" / f"{name}_seed{seed}")
        methods[name] = _score(model, config, env, seed, exact)
        progress(f"seed {seed}: {name} true return {methods[name]['true_return']:.2f}")
    random_score = _score(RandomPolicy(discrete_actions(env.action_space), seed), config, env, seed, None)
    methods["random"] = {**random_score, "scaled_return": 0.0 if exact is not None else None}
    return {"seed": seed, "n_pairs": len(prefs), "methods": methods, "curves": curves, "learners": learners}


def _mean(values: Sequence[float | None]) -> float | None:
    if not values or any(v is None for v in values):
        return None
    return float(np.mean([cast("float", v) for v in values]))


def summarize(config: NeuralConfig, per_seed: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``results.json``: ``{"env", "teacher", "n_pairs", "methods": {name: {"true_return",
    "true_return_std", "scaled_return"}}}`` (means and standard deviations over seeds)."""
    methods = {}
    for name in METHODS:
        returns = [float(s["methods"][name]["true_return"]) for s in per_seed]
        methods[name] = {
            "true_return": float(np.mean(returns)),
            "true_return_std": float(np.std(returns)) if len(returns) > 1 else 0.0,
            "scaled_return": _mean([s["methods"][name]["scaled_return"] for s in per_seed]),
        }
    n_pairs = [int(s["n_pairs"]) for s in per_seed]
    return {
        "env": config.env_id,
        "teacher": config.teacher,
        "n_pairs": round(float(np.mean(n_pairs))) if n_pairs else 0,
        "methods": methods,
    }


def curve_bands(per_seed: Sequence[Mapping[str, Any]], method: str) -> tuple[NDArray[np.float64], ...]:
    """``(timesteps, mean, std)`` of a PPO method's true-return curve over seeds (on the shortest grid)."""
    curves = [np.asarray(s["curves"][method], dtype=np.float64) for s in per_seed if s["curves"].get(method)]
    if not curves:
        empty = np.zeros(0)
        return empty, empty, empty
    n = min(len(c) for c in curves)
    stack = np.stack([c[:n] for c in curves])
    return stack[0, :, 0], stack[:, :, 1].mean(axis=0), stack[:, :, 1].std(axis=0)


def plot_curves(
    per_seed: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], oracle: Oracle, path: Path
) -> Path:
    """``curves.png``: PPO's true return against timesteps (mean ± std over seeds, shaded), with greedy
    Â*, random and the oracle as horizontal lines."""
    from rlhf.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name in PPO_METHODS:
        x, mean, std = curve_bands(per_seed, name)
        if x.size:
            (line,) = ax.plot(x, mean, label=name)
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    styles = {"greedy_advantage": ("k", "--"), "random": ("grey", ":")}
    for name, (color, style) in styles.items():
        ax.axhline(summary["methods"][name]["true_return"], color=color, linestyle=style, label=name)
    if oracle.mean_return is not None:
        ax.axhline(oracle.mean_return, color="tab:green", linestyle="-.", label=f"oracle ({oracle.kind})")
    ax.set_xlabel("PPO timesteps")
    ax.set_ylabel("true return (mean over episodes)")
    n = len(per_seed)
    ax.set_title(f"{summary['env']}: {summary['teacher']} teacher, {summary['n_pairs']} pairs, {n} seed(s)")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def run_comparison(
    config: NeuralConfig,
    seeds: Sequence[int],
    out_dir: Path,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """All seeds; writes ``results.json`` (:func:`summarize`), ``details.json`` (per seed: methods,
    learners, curves; the oracle), ``curves.png``, TensorBoard logs under ``tb/`` and the fitted
    learners under ``models/seed{N}/advantage`` and ``.../regret`` (``NeuralLearner.load``); returns the
    summary."""
    import torch

    from rlhf.io import write_json

    env = make_env(config)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small MLPs (PPO, DQN, the learners): one thread is fastest on a shared CPU
    try:
        oracle = make_oracle(config, env, out_dir)
        if oracle.mean_return is not None:
            progress(f"oracle ({oracle.kind}): true return {oracle.mean_return:.2f}")
        per_seed = [run_seed(config, int(s), oracle, out_dir, progress) for s in seeds]
    finally:
        torch.set_num_threads(threads)
    summary = summarize(config, per_seed)
    details = {
        "config": config.as_dict(),
        "seeds": [int(s) for s in seeds],
        "oracle": {"kind": oracle.kind, "true_return": oracle.mean_return},
        "per_seed": per_seed,
    }
    write_json(out_dir / "details.json", details)
    plot_curves(per_seed, summary, oracle, out_dir / "curves.png")
    write_json(out_dir / "results.json", summary)
    return summary
