"""The neural comparison of issue 10: greedy Â* vs PPO on r̂ (partial return, regret) vs PPO on the true
reward vs random, on any Gymnasium env with discrete actions (thesis §7's recommendation, beyond tables).

Per seed: segments from rollouts (:func:`rlhf.rollouts.collect_pairs`) of a uniformly random policy, or
(``segment_policy="oracle"``) of the DQN oracle with ``segment_epsilon`` random actions mixed in,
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

Every seed's learners and methods are phases of a :class:`~rlhf.experiments.run_folders.PhaseCache` in
the run folder (keyed by the settings and the oracle): a stopped run, run again, recomputes only what
is missing (the learners are refitted, with the same bytes, when a PPO method of their seed is missing).
"""

from __future__ import annotations

import contextlib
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
from rlhf.experiments.neural_report import METHODS, PPO_METHODS, curve_bands, plot_curves, summarize
from rlhf.experiments.run_folders import PhaseCache, RunInterrupted
from rlhf.learners.neural import NeuralAdvantageLearner, NeuralRegretLearner, discrete_actions
from rlhf.models.rollout_batch import ObservationEncoder
from rlhf.rollouts import (
    PolicyPredictor,
    RolloutSegments,
    TabularObservations,
    collect_pairs,
    projected_scaled_return,
)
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
    "collect_segment_pairs",
    "curve_bands",
    "fit_learners",
    "make_env",
    "make_oracle",
    "plot_curves",
    "run_comparison",
    "run_seed",
    "summarize",
]

MODELS_FOLDER = "models"
"""``OUT/models/seed{N}/{advantage,regret}``: the fitted learners (``NeuralLearner.load``)."""
OracleKind = Literal["auto", "tabular", "dqn", "cached"]
SegmentPolicy = Literal["random", "oracle"]
PHASES_VERSION = 1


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
    segment_policy: SegmentPolicy = "random"
    """Whose rollouts the segments are cut from: ``"random"`` (uniform actions) or ``"oracle"`` (the DQN
    oracle's greedy actions, each replaced by a uniformly random one with probability
    ``segment_epsilon``) — on CartPole, random rollouts only cover states near the upright start."""
    segment_epsilon: float = 0.0
    """ε of ``segment_policy="oracle"`` (1 is the random policy)."""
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
        if self.segment_policy not in ("random", "oracle"):
            raise ValueError(f"--segment-policy: expected random or oracle, got {self.segment_policy!r}")
        if not 0 <= self.segment_epsilon <= 1:
            raise ValueError(f"--segment-epsilon: expected 0 <= epsilon <= 1, got {self.segment_epsilon}")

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
    if config.segment_policy == "oracle" and kind not in ("dqn", "cached"):
        raise ValueError(
            f"--segment-policy oracle: needs a DQN oracle (--oracle dqn or cached), here the oracle is "
            f"{kind!r}; use --segment-policy random"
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


def collect_segment_pairs(
    config: NeuralConfig, env: gym.Env[Any, Any], oracle: Oracle, seed: int
) -> tuple[RolloutSegments, RolloutSegments]:
    """The seed's unlabelled pairs: rollouts of the random policy, or of the oracle with ε random actions
    (``config.segment_policy``), all from ``np.random.default_rng(seed)``.

    Raises:
        ValueError: ``segment_policy="oracle"`` with an oracle that is not a policy (no ``predict``).
    """
    policy: PolicyPredictor | None = None
    epsilon = 0.0
    if config.segment_policy == "oracle":
        if not isinstance(oracle.oracle, PolicyPredictor):
            raise ValueError(
                f"--segment-policy oracle: the {oracle.kind} oracle is not a policy (no predict); "
                "use --segment-policy random"
            )
        policy, epsilon = oracle.oracle, config.segment_epsilon
    meta = {"segment_policy": config.segment_policy, "segment_epsilon": epsilon}
    return collect_pairs(
        env, policy, config.n_pairs, np.random.default_rng(seed), epsilon=epsilon, metadata=meta
    )


def phase_cache(config: NeuralConfig, oracle: Oracle, out_dir: Path) -> PhaseCache:
    """The run folder's cache of finished learners and methods, keyed by the settings and the oracle."""
    settings = {**config.as_dict(), "oracle_kind": oracle.kind, "oracle_return": oracle.mean_return}
    return PhaseCache(out_dir, settings, version=PHASES_VERSION)


def _phase_names(seed: int) -> list[str]:
    return [f"seed{seed}_learners", *(f"seed{seed}_{m}" for m in METHODS)]


def fit_learners(
    config: NeuralConfig,
    env: gym.Env[Any, Any],
    seed: int,
    oracle: Oracle,
    progress: Callable[[str], None] = lambda _: None,
) -> tuple[NeuralAdvantageLearner, NeuralRegretLearner, int]:
    """The seed's pairs (:func:`collect_segment_pairs`), labelled by the teacher, and both learners fitted
    on them: ``(Â* learner, regret learner, number of labelled pairs)`` (deterministic in ``seed``)."""
    first, second = collect_segment_pairs(config, env, oracle, seed)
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
    progress(f"seed {seed}: learners fitted")
    return advantage, regret, len(prefs)


def run_seed(
    config: NeuralConfig,
    seed: int,
    oracle: Oracle,
    out_dir: Path,
    progress: Callable[[str], None] = lambda _: None,
    cache: PhaseCache | None = None,
) -> dict[str, Any]:
    """One seed of the comparison: ``{"methods": {name: {"true_return", "scaled_return"}}, "curves":
        {ppo method: [(timesteps, true return), ...]}, "learners": {...}}``.

        Its phases (the learners' fit statistics, then each method) are kept in ``cache`` (default: the run
        folder's, :func:`phase_cache`); stored ones are read back, and the learners are fitted only if a
        method that needs them is missing: loaded from ``models/`` where the run saved them, else fitted
    again (deterministically: same seed, same networks)."""
    cache = cache if cache is not None else phase_cache(config, oracle, out_dir)
    env = make_env(config)
    exact = (
        PolicyEvaluator.from_mdp(cast("RewardMDP", env.unwrapped), gamma=config.gamma)
        if _tabular(env)
        else None
    )
    fitted: list[tuple[NeuralAdvantageLearner, NeuralRegretLearner, int]] = []
    stored_fit: list[Mapping[str, Any]] = []

    def learners() -> tuple[NeuralAdvantageLearner, NeuralRegretLearner, int]:
        if not fitted and stored_fit:  # a resumed seed: the learners saved by the run, if readable
            with contextlib.suppress(ValueError, KeyError, TypeError):
                saved = stored_fit[0]["learners"]
                advantage = NeuralAdvantageLearner.load(out_dir / saved["advantage"]["saved"], config.device)
                regret = NeuralRegretLearner.load(out_dir / saved["regret"]["saved"], config.device)
                fitted.append((advantage, regret, int(stored_fit[0]["n_pairs"])))
                progress(f"seed {seed}: learners loaded from {out_dir / MODELS_FOLDER}")
        if not fitted:
            fitted.append(fit_learners(config, env, seed, oracle, progress))
        return fitted[0]

    def fit_stats() -> dict[str, Any]:
        advantage, regret, n_pairs = learners()
        stats: dict[str, dict[str, Any]] = {}
        for name, lr in (("advantage", advantage), ("regret", regret)):
            saved = lr.save(out_dir / MODELS_FOLDER / f"seed{seed}" / name)
            stats[name] = {
                "saved": str(saved.relative_to(out_dir)),
                "epochs": lr.epochs_done_,
                "best_epoch": lr.best_epoch_,
                "val_loss": lr.best_val_loss_,
                "train_seconds": round(lr.train_time_, 3),
                "pair_epochs_per_second": round(lr.pair_epochs_per_second_, 1),
            }
        return {"n_pairs": n_pairs, "learners": stats}

    fit = cache.run(f"seed{seed}_learners", fit_stats)
    if not fitted:
        stored_fit.append(fit)
    methods: dict[str, dict[str, Any]] = {
        "greedy_advantage": cache.run(
            f"seed{seed}_greedy_advantage",
            lambda: _score(learners()[0].greedy_policy(), config, env, seed, exact),
        )
    }
    curves: dict[str, list[tuple[int, float]]] = {}
    for name in PPO_METHODS:

        def ppo(name: str = name) -> dict[str, Any]:
            reward = None
            if name == "ppo_partial_return":
                reward = ActionValueReward(learners()[0])
            elif name == "ppo_regret":
                reward = ActionValueReward(learners()[1])
            model, points = _ppo(config, seed, reward, out_dir / "tb" / f"{name}_seed{seed}")
            return {**_score(model, config, env, seed, exact), "curve": np.asarray(points, dtype=np.float64)}

        stored = cache.run(f"seed{seed}_{name}", ppo)
        curves[name] = [(int(t), float(r)) for t, r in np.asarray(stored.pop("curve")).reshape(-1, 2)]
        methods[name] = stored
        progress(f"seed {seed}: {name} true return {methods[name]['true_return']:.2f}")

    def random_score() -> dict[str, Any]:
        score = _score(RandomPolicy(discrete_actions(env.action_space), seed), config, env, seed, None)
        return {**score, "scaled_return": 0.0 if exact is not None else None}

    methods["random"] = cache.run(f"seed{seed}_random", random_score)
    return {
        "seed": seed,
        "n_pairs": int(fit["n_pairs"]),
        "methods": methods,
        "curves": curves,
        "learners": fit["learners"],
    }


def run_comparison(
    config: NeuralConfig,
    seeds: Sequence[int],
    out_dir: Path,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """All seeds; writes ``results.json`` (:func:`summarize`), ``details.json`` (per seed: methods,
    learners, curves; the oracle), ``curves.png``, TensorBoard logs under ``tb/`` and the fitted
    learners under ``models/seed{N}/advantage`` and ``.../regret`` (``NeuralLearner.load``); returns the
    summary. Finished phases are kept in ``out_dir/phases/`` (:func:`phase_cache`): run again after a
    stop, it resumes.

    Raises:
        RunInterrupted: Ctrl-C or SIGTERM (as ``KeyboardInterrupt``); the finished phases are kept.
    """
    import torch

    from rlhf.io import write_json

    env = make_env(config)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small MLPs (PPO, DQN, the learners): one thread is fastest on a shared CPU
    total = len(seeds) * len(_phase_names(0))
    cache: PhaseCache | None = None
    try:
        oracle = make_oracle(config, env, out_dir)
        if oracle.mean_return is not None:
            progress(f"oracle ({oracle.kind}): true return {oracle.mean_return:.2f}")
        cache = phase_cache(config, oracle, out_dir)
        stored = sum(cache.stored(n) for s in seeds for n in _phase_names(int(s)))
        if stored:
            progress(f"resuming: {stored} of {total} phases already done in {out_dir}")
        per_seed = [run_seed(config, int(s), oracle, out_dir, progress, cache) for s in seeds]
    except KeyboardInterrupt as e:
        if isinstance(e, RunInterrupted) or cache is None:
            raise
        raise cache.interrupted(total, e) from None
    finally:
        torch.set_num_threads(threads)
    summary = summarize(config.env_id, config.teacher, per_seed)
    details = {
        "config": config.as_dict(),
        "seeds": [int(s) for s in seeds],
        "oracle": {"kind": oracle.kind, "true_return": oracle.mean_return},
        "per_seed": per_seed,
    }
    write_json(out_dir / "details.json", details)
    plot_curves(per_seed, summary, oracle.kind, oracle.mean_return, out_dir / "curves.png")
    write_json(out_dir / "results.json", summary)
    return summary
