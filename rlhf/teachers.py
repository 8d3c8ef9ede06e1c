"""Synthetic teachers for rollout segments, with BPref-style irrationalities (thesis Eqs. 2, 5, 6, 8).

A teacher labels pairs of :class:`~rlhf.rollouts.RolloutSegments`: ``teacher(first, second) -> labels``
with ``labels[i] = P(first_i ≻ second_i)`` in ``{0, 0.5, 1}`` (or ``{0, 1}`` when stochastic), and
**NaN for a pair the teacher skipped** (:func:`label_pairs` drops those and counts them). Both models
score a segment by a sum over its transitions of a per-transition quantity ``g`` (Eq. 8):

* :class:`PartialReturnTeacher`: ``g = r``, the env's reward of each transition (Eq. 2);
* :class:`RegretTeacher`: ``g = A*(s_t, a_t)``, from an :class:`AdvantageOracle`, so the score is
  ``−regret(σ) = Σ_t A*(s_t, a_t)`` (Eq. 5) and ``P(σ1 ≻ σ2) = logistic(β (regret(σ2) − regret(σ1)))``
  (Eq. 6). Oracles: :class:`TabularAdvantageOracle` (exact ``A*`` by value iteration where the MDP is
  known, e.g. the delivery domain) and :class:`DQNAdvantageOracle` (``A*(s, a) ≈ Q(s, a) − max_a' Q(s, a')``
  of an SB3 DQN agent trained once on the true reward and cached in a run folder,
  :func:`train_dqn_oracle`).

Absorbing-state transitions contribute 0 to both (zero reward; A* = 0).

**Irrationalities** (Lee et al. 2021, "B-Pref"; their scripted teacher's parameters, applied in its
order; each composes with either model):

1. ``skip_threshold`` *t*: a pair is **skipped** (label NaN) when ``max(S1, S2) ≤ t`` for the
   undiscounted scores ``S = Σ_t g_t``: neither segment is good enough to judge (B-Pref's rule; it
   sets *t* = ε_skip × the average return of a segment). For the regret model scores are ≤ 0, so *t*
   is negative: a pair is skipped when both segments have regret ≥ −t. ``None`` (default): no skips.
2. ``equal_threshold`` *e*: the label is 0.5 ("equally preferable") when ``|S1 − S2| < e``
   (undiscounted; applied last, so it overrides a mistake). Default 0: off.
3. ``myopic_gamma`` γ_m: the preference compares ``Σ_t γ_m^(L−1−t) g_t``: the last transition has
   weight 1 and earlier ones less (a teacher who remembers the end best). Default 1: off.
4. ``noise``: ``"noiseless"`` (the sign rule, ties → 0.5, see
   :func:`rlhf.labelers.noiseless_labels`) or ``"stochastic"`` (Bernoulli of ``logistic(β Δ)``).
5. ``mistake_rate`` ε: each label is flipped (``1 − label``) with probability ε. Default 0.

Every random choice comes from an explicit ``numpy.random.Generator`` (the call's ``rng``, else the
teacher's): first the Boltzmann uniforms, then the mistake uniforms, one per pair each, so the
stochastic labels of a teacher without irrationalities equal :class:`rlhf.labelers.RegretLabeler`'s
for the same generator state.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from rlhf.io import write_json
from rlhf.labelers import DEFAULT_TIE_TOL, NOISE_MODELS, Noise, boltzmann_probability, noiseless_labels
from rlhf.planning import DEFAULT_GAMMA, value_iteration
from rlhf.rollouts import RolloutPreferences, RolloutSegments

__all__ = [
    "DQN_HYPERPARAMETERS",
    "AdvantageOracle",
    "DQNAdvantageOracle",
    "PartialReturnTeacher",
    "RegretTeacher",
    "TabularAdvantageOracle",
    "Teacher",
    "label_pairs",
    "train_dqn_oracle",
]

TeacherModel = Literal["partial_return", "regret"]


# --------------------------------------------------------------------------- protocols


@runtime_checkable
class Teacher(Protocol):
    """``(first, second) -> labels (N,)``: ``P(first ≻ second)``, NaN where the pair was skipped."""

    def __call__(
        self, first: RolloutSegments, second: RolloutSegments, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]: ...


@runtime_checkable
class AdvantageOracle(Protocol):
    """Gives ``A*(s_t, a_t)`` for every transition of a segment batch."""

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*`` of each transition (≤ 0), 0 on absorbing-state transitions."""
        ...


# --------------------------------------------------------------------------- oracles


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a = np.array(a, dtype=np.float64, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class TabularAdvantageOracle:
    """Exact ``A* = Q* − V*`` of a tabular MDP, read at the segments' tabular states (``info["state"]``).

    Args:
        advantages: ``(S, A)``, ≤ 0 (zero on terminal states), e.g. from :meth:`from_mdp`.
    """

    advantages: NDArray[np.float64] = field(repr=False)
    """``(S, A)``: A* under the true reward."""

    def __post_init__(self) -> None:
        adv = np.asarray(self.advantages, dtype=np.float64)
        if adv.ndim != 2 or adv.size == 0 or not np.all(np.isfinite(adv)):
            raise ValueError(
                f"TabularAdvantageOracle: advantages must be a finite (S, A) table, got {adv.shape}"
            )
        if adv.max() > 1e-8 * max(1.0, float(np.abs(adv).max())):
            raise ValueError(
                f"TabularAdvantageOracle: optimal advantages must be <= 0, found {adv.max():.6g}"
            )
        object.__setattr__(self, "advantages", _readonly(adv))

    @classmethod
    def from_mdp(cls, mdp: Any, gamma: float = DEFAULT_GAMMA) -> TabularAdvantageOracle:
        """Value iteration on ``mdp``'s true expected reward.

        Args:
            mdp: an object with ``reward_matrix (S, A)``, ``terminal_mask (S,)`` and ``transition_sparse``
                ``(S·A, S)`` or ``transition_matrix (S, A, S)`` (``DeliveryEnv``, ``DeliveryMDP``).
            gamma: discount of ``V*``/``Q*`` (the regret labels' γ).

        Raises:
            ValueError: if ``V*`` is infinite (γ = 1 and a loop that pays reward forever).
        """
        p = getattr(mdp, "transition_sparse", None)
        if p is None:
            p = mdp.transition_matrix
        res = value_iteration(p, mdp.reward_matrix, mdp.terminal_mask, gamma)
        if res.diverged:
            raise ValueError(
                f"TabularAdvantageOracle: V* is infinite at gamma = {gamma} (a loop pays reward forever); "
                "use gamma < 1"
            )
        return cls(res.advantages)

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(s_t, a_t)``; 0 where absorbing."""
        if segments.states is None:
            raise ValueError(
                "TabularAdvantageOracle: the segments have no tabular states (the env's info has no 'state'); "
                "use a DQNAdvantageOracle for this env"
            )
        s_count, a_count = self.advantages.shape
        if segments.n_actions != a_count or (len(segments) and segments.states.max() >= s_count):
            raise ValueError(
                f"TabularAdvantageOracle: segments (states up to {segments.states.max()}, {segments.n_actions} "
                f"actions) do not fit an MDP of {s_count} states and {a_count} actions"
            )
        adv = self.advantages[segments.states[:, :-1], segments.actions]
        return np.where(segments.absorbing, 0.0, adv)


# Hyperparameters of RL Baselines3 Zoo (hyperparams/dqn.yml) for the classic-control envs.
DQN_HYPERPARAMETERS: dict[str, dict[str, Any]] = {
    "CartPole-v1": {
        "learning_rate": 2.3e-3, "batch_size": 64, "buffer_size": 100_000, "learning_starts": 1000,
        "gamma": 0.99, "target_update_interval": 10, "train_freq": 256, "gradient_steps": 128,
        "exploration_fraction": 0.16, "exploration_final_eps": 0.04,
        "policy_kwargs": {"net_arch": [256, 256]}, "n_timesteps": 50_000,
    },
    "MountainCar-v0": {
        "learning_rate": 4e-3, "batch_size": 128, "buffer_size": 10_000, "learning_starts": 1000,
        "gamma": 0.98, "target_update_interval": 600, "train_freq": 16, "gradient_steps": 8,
        "exploration_fraction": 0.2, "exploration_final_eps": 0.07,
        "policy_kwargs": {"net_arch": [256, 256]}, "n_timesteps": 120_000,
    },
    "Acrobot-v1": {
        "learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000, "learning_starts": 0,
        "gamma": 0.99, "target_update_interval": 250, "train_freq": 4, "gradient_steps": -1,
        "exploration_fraction": 0.12, "exploration_final_eps": 0.1,
        "policy_kwargs": {"net_arch": [256, 256]}, "n_timesteps": 100_000,
    },
}  # fmt: skip
"""Per env id: SB3 ``DQN`` keyword arguments plus the zoo's ``n_timesteps`` (the default budget)."""

ORACLE_FORMAT = "rlhf.dqn_advantage_oracle"
ORACLE_FORMAT_VERSION = 1


class DQNAdvantageOracle:
    """``A*(s, a) ≈ Q(s, a) − max_a' Q(s, a')`` of a trained SB3 ``DQN`` (Eq. 5's −regret per transition).

    By construction ``max_a A*(s, a) = 0`` in every state. It is also a policy (``predict`` is the DQN's,
    greedy on ``Q``): the ceiling to compare learned behaviour against. Build it with
    :func:`train_dqn_oracle` (trains once, then loads from its run folder) or :meth:`load`.

    Args:
        model: a trained ``stable_baselines3.DQN``.
        config: the run folder's ``config.json`` content (settings and measured return).
    """

    def __init__(self, model: Any, config: Mapping[str, Any] | None = None) -> None:
        from stable_baselines3 import DQN

        if not isinstance(model, DQN):
            raise TypeError(
                f"DQNAdvantageOracle: expected a stable_baselines3.DQN, got {type(model).__name__}"
            )
        self.model = model
        self.config: dict[str, Any] = dict(config or {})
        self.n_actions = int(model.action_space.n)  # type: ignore[attr-defined]

    @property
    def mean_return(self) -> float | None:
        """Mean return of the greedy agent over the evaluation episodes (``config.json``)."""
        value = self.config.get("mean_return")
        return None if value is None else float(value)

    def q_values(self, observations: NDArray[Any], batch_size: int = 65_536) -> NDArray[np.float64]:
        """``(n, A)``: ``Q(o, ·)`` for a batch of observations ``(n, *obs_shape)``."""
        import torch

        obs = np.asarray(observations)
        n = obs.shape[0]
        out = np.zeros((n, self.n_actions))
        self.model.policy.set_training_mode(False)
        with torch.no_grad():
            for lo in range(0, n, batch_size):
                tensor, _ = self.model.policy.obs_to_tensor(obs[lo : lo + batch_size])
                out[lo : lo + batch_size] = self.model.q_net(tensor).cpu().numpy()
        return out

    def advantages(self, observations: NDArray[Any]) -> NDArray[np.float64]:
        """``(n, A)``: ``Q(o, a) − max_a' Q(o, a')`` (≤ 0, max 0)."""
        q = self.q_values(observations)
        return q - q.max(axis=1, keepdims=True)

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(o_t, a_t)``; 0 where absorbing."""
        if segments.n_actions != self.n_actions:
            raise ValueError(
                f"DQNAdvantageOracle: the agent has {self.n_actions} actions, the segments {segments.n_actions}"
            )
        n, length = segments.actions.shape
        obs = segments.observations[:, :-1].reshape(n * length, *segments.observation_shape)
        adv = self.advantages(obs)[np.arange(n * length), segments.actions.reshape(-1)].reshape(n, length)
        return np.where(segments.absorbing, 0.0, adv)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[Any], Any]:
        """The DQN's ``predict`` (SB3 contract)."""
        return self.model.predict(observation, state, episode_start, deterministic)  # type: ignore[no-any-return]

    @classmethod
    def load(cls, run_dir: str | os.PathLike[str], device: str = "auto") -> DQNAdvantageOracle:
        """Load an oracle saved by :func:`train_dqn_oracle` (``model.zip`` + ``config.json``).

        Only load folders you trust: SB3 model files may hold pickled Python objects.
        """
        from stable_baselines3 import DQN

        run_dir = Path(run_dir)
        config = _read_config(run_dir)
        model_path = run_dir / "model.zip"
        if not model_path.exists():
            raise ValueError(
                f"{run_dir}: config.json is there but model.zip is missing; delete the folder and retrain"
            )
        return cls(DQN.load(model_path, device=device), config)


def _read_config(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "config.json"
    try:
        config = json.loads(path.read_text())
    except OSError as e:
        raise ValueError(f"{path}: cannot read the oracle's config ({e.strerror})") from None
    except (json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"{path}: not valid JSON ({type(e).__name__})") from None
    if not isinstance(config, dict) or config.get("format") != ORACLE_FORMAT:
        raise ValueError(f"{path}: not a DQN advantage oracle's config (expected format {ORACLE_FORMAT!r})")
    if config.get("format_version") != ORACLE_FORMAT_VERSION:
        raise ValueError(
            f"{path}: unsupported format_version {config.get('format_version')!r} (this version reads "
            f"{ORACLE_FORMAT_VERSION})"
        )
    return config


def train_dqn_oracle(
    env_id: str,
    run_dir: str | os.PathLike[str],
    *,
    seed: int = 0,
    total_timesteps: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    hyperparameters: Mapping[str, Any] | None = None,
    n_eval_episodes: int = 20,
    device: str = "auto",
) -> DQNAdvantageOracle:
    """Train an SB3 ``DQN`` on the env's true reward once, cache it in ``run_dir``, return the oracle.

    If ``run_dir/config.json`` exists and holds the same settings, the cached agent is loaded instead
    (no training); other settings raise. The folder gets ``model.zip`` (SB3 ``save``), ``config.json``
    (the settings, the greedy agent's mean and std return over ``n_eval_episodes`` evaluation
    episodes, training time, library versions) and SB3's ``progress.csv``; ``config.json`` is
    written last, so a killed run leaves no cache that looks complete.

    Args:
        env_id: a registered Gymnasium id (``gym.make(env_id, **env_kwargs)``), discrete actions.
        run_dir: the cache folder (created).
        seed: SB3's seed (it seeds Python's, NumPy's and torch's global generators, as SB3 does) and the
            evaluation env's.
        total_timesteps: training steps (default: the zoo's ``n_timesteps`` for known ids, else 100,000).
        env_kwargs: JSON-able keyword arguments of ``gym.make``.
        hyperparameters: ``DQN`` keyword arguments (default :data:`DQN_HYPERPARAMETERS` for known ids,
            else SB3's defaults); JSON-able.
        n_eval_episodes: evaluation episodes for the reported return (deterministic policy).
        device: torch device of the agent.

    Raises:
        ValueError: ``run_dir`` holds an oracle trained with other settings, or its files are damaged.
    """
    import gymnasium as gym
    import stable_baselines3
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.logger import configure

    run_dir = Path(run_dir)
    zoo = dict(DQN_HYPERPARAMETERS.get(env_id, {}))
    default_steps = int(zoo.pop("n_timesteps", 100_000))
    params = dict(zoo if hyperparameters is None else hyperparameters)
    settings = {
        "env_id": env_id,
        "env_kwargs": dict(env_kwargs or {}),
        "seed": int(seed),
        "total_timesteps": int(default_steps if total_timesteps is None else total_timesteps),
        "hyperparameters": params,
        "n_eval_episodes": int(n_eval_episodes),
    }
    try:
        settings = json.loads(json.dumps(settings, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"train_dqn_oracle: settings must be JSON-able ({e})") from None
    if (run_dir / "config.json").exists():
        cached = _read_config(run_dir)
        if cached.get("settings") != settings:
            old = cached.get("settings") or {}
            diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise ValueError(
                f"{run_dir}: holds a DQN oracle trained with other settings (differing: {diff}); use another "
                "folder or delete this one"
            )
        return DQNAdvantageOracle.load(run_dir, device=device)
    run_dir.mkdir(parents=True, exist_ok=True)
    env = gym.make(env_id, **settings["env_kwargs"])
    start = time.perf_counter()
    model = DQN("MlpPolicy", env, seed=settings["seed"], device=device, verbose=0, **params)
    model.set_logger(configure(str(run_dir), ["csv"]))  # not SB3's default temp folder
    model.learn(total_timesteps=settings["total_timesteps"])
    train_seconds = time.perf_counter() - start
    eval_env = make_vec_env(env_id, n_envs=1, seed=settings["seed"] + 1, env_kwargs=settings["env_kwargs"])
    returns, _ = evaluate_policy(
        model,
        eval_env,
        n_eval_episodes=settings["n_eval_episodes"],
        deterministic=True,
        return_episode_rewards=True,
    )
    mean, std = float(np.mean(returns)), float(np.std(returns))
    tmp = run_dir / ".model.tmp.zip"
    model.save(tmp)
    os.replace(tmp, run_dir / "model.zip")
    config = {
        "format": ORACLE_FORMAT,
        "format_version": ORACLE_FORMAT_VERSION,
        "settings": settings,
        "mean_return": float(mean),
        "std_return": float(std),
        "train_seconds": round(train_seconds, 3),
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
        },
    }
    write_json(run_dir / "config.json", config)
    return DQNAdvantageOracle(model, config)


# --------------------------------------------------------------------------- teachers


def _check_rng(rng: Any, name: str) -> None:
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise TypeError(f"{name}: rng must be a numpy.random.Generator, got {type(rng).__name__}")


@dataclass(frozen=True, eq=False, kw_only=True)
class _Teacher:
    noise: Noise = "noiseless"
    """``"noiseless"`` (sign rule, ties 0.5) or ``"stochastic"`` (Boltzmann draw)."""
    beta: float = 1.0
    """Boltzmann scale β > 0 of stochastic labels and :meth:`probabilities`."""
    rng: np.random.Generator | None = field(default=None, repr=False)
    """Default generator (a call's ``rng`` takes precedence)."""
    myopic_gamma: float = 1.0
    """γ_m ∈ (0, 1]: weight γ_m^(L−1−t) of transition t in the preference (1 = off)."""
    mistake_rate: float = 0.0
    """ε ∈ [0, 1]: probability of flipping each label."""
    skip_threshold: float | None = None
    """Skip a pair when ``max(S1, S2) ≤ skip_threshold`` (None = never)."""
    equal_threshold: float = 0.0
    """Label 0.5 when ``|S1 − S2| < equal_threshold`` (0 = off)."""
    tie_tol: float = DEFAULT_TIE_TOL
    """Relative tie tolerance of the noiseless rule."""

    model: TeacherModel = field(init=False)

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.noise not in NOISE_MODELS:
            raise ValueError(f"{name}: noise must be one of {NOISE_MODELS}, got {self.noise!r}")
        if not (np.isfinite(self.beta) and self.beta > 0):
            raise ValueError(f"{name}: beta must be a finite number > 0, got {self.beta!r}")
        if not (0.0 < self.myopic_gamma <= 1.0):
            raise ValueError(f"{name}: myopic_gamma must be in (0, 1], got {self.myopic_gamma!r}")
        if not (0.0 <= self.mistake_rate <= 1.0):
            raise ValueError(
                f"{name}: mistake_rate must be a probability in [0, 1], got {self.mistake_rate!r}"
            )
        if self.skip_threshold is not None and not np.isfinite(self.skip_threshold):
            raise ValueError(
                f"{name}: skip_threshold must be a finite number or None, got {self.skip_threshold!r}"
            )
        if not (np.isfinite(self.equal_threshold) and self.equal_threshold >= 0):
            raise ValueError(
                f"{name}: equal_threshold must be a finite number >= 0, got {self.equal_threshold!r}"
            )
        if not (np.isfinite(self.tie_tol) and self.tie_tol >= 0):
            raise ValueError(f"{name}: tie_tol must be a finite number >= 0, got {self.tie_tol!r}")
        _check_rng(self.rng, name)

    # ----------------------------------------------------------------- scores
    def transition_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``g`` of each transition (Eq. 8)."""
        raise NotImplementedError

    def scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N,)``: ``S = Σ_t g_t`` (undiscounted: partial return, or −regret)."""
        return np.asarray(self.transition_scores(segments).sum(axis=1))

    def myopic_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N,)``: ``Σ_t γ_m^(L−1−t) g_t`` (equal to :meth:`scores` when γ_m = 1)."""
        g = self.transition_scores(segments)
        if self.myopic_gamma == 1.0:
            return np.asarray(g.sum(axis=1))
        weights = self.myopic_gamma ** np.arange(g.shape[1] - 1, -1, -1, dtype=np.float64)
        return np.asarray(g @ weights)

    def _check_pair(self, first: RolloutSegments, second: RolloutSegments) -> None:
        if not isinstance(first, RolloutSegments) or not isinstance(second, RolloutSegments):
            raise ValueError(f"{type(self).__name__}: first and second must be RolloutSegments")
        if len(first) != len(second):
            raise ValueError(
                f"{type(self).__name__}: first has {len(first)} segments but second has {len(second)}"
            )

    def probabilities(self, first: RolloutSegments, second: RolloutSegments) -> NDArray[np.float64]:
        """``(N,)``: ``logistic(β Δ)`` of the (myopic) score difference, before skips and mistakes."""
        self._check_pair(first, second)
        return boltzmann_probability(self.myopic_scores(first) - self.myopic_scores(second), self.beta)

    def __call__(
        self, first: RolloutSegments, second: RolloutSegments, rng: np.random.Generator | None = None
    ) -> NDArray[np.float64]:
        """Labels ``P(first ≻ second)`` ``(N,)``, NaN for skipped pairs (see the module docstring).

        Raises:
            ValueError: stochastic labels or mistakes without a generator.
        """
        self._check_pair(first, second)
        _check_rng(rng, type(self).__name__)
        gen = rng if rng is not None else self.rng
        if gen is None and (self.noise == "stochastic" or self.mistake_rate > 0):
            raise ValueError(
                f"{type(self).__name__}: stochastic labels and mistakes need an rng (numpy.random.Generator)"
            )
        g1, g2 = self.transition_scores(first), self.transition_scores(second)
        s1, s2 = g1.sum(axis=1), g2.sum(axis=1)
        if self.myopic_gamma != 1.0:
            weights = self.myopic_gamma ** np.arange(g1.shape[1] - 1, -1, -1, dtype=np.float64)
            d1, d2 = g1 @ weights, g2 @ weights
        else:
            d1, d2 = s1, s2
        n = s1.shape[0]
        if self.noise == "noiseless":
            labels = noiseless_labels(d1, d2, self.tie_tol)
        else:
            assert gen is not None
            labels = (gen.random(n) < boltzmann_probability(d1 - d2, self.beta)).astype(np.float64)
        if self.mistake_rate > 0:
            assert gen is not None
            flip = gen.random(n) < self.mistake_rate
            labels = np.where(flip, 1.0 - labels, labels)
        if self.equal_threshold > 0:
            labels = np.where(np.abs(s1 - s2) < self.equal_threshold, 0.5, labels)
        if self.skip_threshold is not None:
            labels = np.where(np.maximum(s1, s2) <= self.skip_threshold, np.nan, labels)
        return np.asarray(labels, dtype=np.float64)

    def settings(self) -> dict[str, Any]:
        """JSON-able description (for a dataset's metadata)."""
        return {
            "teacher": self.model,
            "noise": self.noise,
            "beta": float(self.beta),
            "myopic_gamma": float(self.myopic_gamma),
            "mistake_rate": float(self.mistake_rate),
            "skip_threshold": None if self.skip_threshold is None else float(self.skip_threshold),
            "equal_threshold": float(self.equal_threshold),
        }


@dataclass(frozen=True, eq=False, kw_only=True)
class PartialReturnTeacher(_Teacher):
    """Prefers the segment with the larger (myopic) sum of the env's rewards (Eq. 2).

    Keyword arguments: ``noise, beta, rng, myopic_gamma, mistake_rate, skip_threshold,
    equal_threshold, tie_tol`` (module docstring).
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "model", "partial_return")

    def transition_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: the env's reward of each transition (0 where absorbing)."""
        return np.asarray(segments.rewards, dtype=np.float64)


@dataclass(frozen=True, eq=False, kw_only=True)
class RegretTeacher(_Teacher):
    """Prefers the segment with the smaller (myopic) regret ``−Σ_t A*(s_t, a_t)`` (Eqs. 5–6).

    Args:
        oracle: an :class:`AdvantageOracle` (:class:`TabularAdvantageOracle` where the MDP is known,
            :class:`DQNAdvantageOracle` otherwise).
        noise, beta, rng, myopic_gamma, mistake_rate, skip_threshold, equal_threshold, tie_tol: see the
            module docstring.
    """

    oracle: AdvantageOracle = field(repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.oracle, AdvantageOracle):
            raise TypeError(
                "RegretTeacher: oracle must have transition_advantages(segments) (a TabularAdvantageOracle or "
                f"a DQNAdvantageOracle), got {type(self.oracle).__name__}"
            )
        object.__setattr__(self, "model", "regret")

    def transition_scores(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(s_t, a_t)`` (0 where absorbing)."""
        adv = np.asarray(self.oracle.transition_advantages(segments), dtype=np.float64)
        if adv.shape != segments.actions.shape:
            raise ValueError(
                f"RegretTeacher: oracle gave advantages {adv.shape}, expected {segments.actions.shape}"
            )
        return adv

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "oracle": type(self.oracle).__name__}


def label_pairs(
    first: RolloutSegments,
    second: RolloutSegments,
    teacher: Teacher,
    rng: np.random.Generator | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> RolloutPreferences:
    """Label pairs with ``teacher`` and keep the answered ones as :class:`~rlhf.rollouts.RolloutPreferences`.

    The metadata records ``n_asked``, ``n_skipped``, the teacher's settings (for this module's teachers)
    and ``metadata``.
    """
    if not isinstance(teacher, Teacher):
        raise TypeError(
            f"label_pairs: teacher must be callable (first, second) -> labels, got {type(teacher).__name__}"
        )
    labels = np.asarray(teacher(first, second, rng), dtype=np.float64)
    if labels.shape != (len(first),):
        raise ValueError(
            f"label_pairs: teacher gave labels of shape {labels.shape}, expected ({len(first)},)"
        )
    keep = ~np.isnan(labels)
    meta: dict[str, Any] = {"n_asked": len(first), "n_skipped": int((~keep).sum())}
    if isinstance(teacher, _Teacher):
        meta.update(teacher.settings())
    meta.update(metadata or {})
    return RolloutPreferences(first[keep], second[keep], labels[keep], meta)
