"""The online-loop experiment on any Gymnasium env with discrete actions (issue 11: CartPole-v1,
Acrobot-v1, …): neural reward ensembles (:mod:`rlhf.online_neural`), an SB3 agent (PPO or DQN) trained
each round on the learned reward, warm-started, true return against queries used.

Methods are named as on the delivery task (:func:`rlhf.experiments.online.parse_method`):

* ``<selector>_partial_return`` — :class:`~rlhf.learners.neural.NeuralRewardLearner` (r̂ under partial
  return, imitation's model), the agent trained on r̂;
* ``<selector>_regret`` — :class:`~rlhf.learners.neural.NeuralRegretLearner` (r̂ under regret, Ṽ* from a
  Bellman-consistent Q-network), the agent trained on r̂;
* ``greedy_advantage_<selector>`` — :class:`~rlhf.learners.neural.NeuralAdvantageLearner` (Â*), acted on
  greedily (no RL; the agent budget is unused).

The regret teacher labels with an oracle's ``A*(s, a) = Q(s, a) − max_a' Q(s, a')``: a folder holding
either the venv-neutral arrays of ``benchmarks/peers`` (``oracle.json`` + ``q_net.npz``, format
``peers.q_mlp``: the oracle imitation's side of the peer benchmark labels with) or a
:func:`rlhf.teachers.train_dqn_oracle` run folder (``config.json`` + ``model.zip``); without
``oracle_dir`` one is trained once into ``out/oracle``. ``true_return`` is the agent's mean
undiscounted return under the env's reward over ``eval_episodes`` deterministic episodes (reset seeds
``10 000 + i``, as ``benchmarks/peers/run_imitation.py``); ``queries_to_90`` per seed is the first
``queries_used`` at which it reaches ``R_random + 0.9 (R_oracle − R_random)`` on the same seeds.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from rlhf.experiments.online import aggregate, parse_method, plot_curves
from rlhf.experiments.runner import run_folder
from rlhf.io import read_json, read_npz, write_json
from rlhf.learners.neural import (
    NeuralAdvantageLearner,
    NeuralLearner,
    NeuralRegretLearner,
    NeuralRewardLearner,
    discrete_actions,
)
from rlhf.loop import SCHEDULES, ImprovableAgent, OnlineLoop, QuerySchedule
from rlhf.models.rollout_batch import ObservationEncoder
from rlhf.online_neural import GreedyNeuralAgent, NeuralEnsemble, SB3RewardAgent
from rlhf.queries import make_selector
from rlhf.rollouts import PolicyPredictor, RolloutSegments
from rlhf.teachers import (
    DQN_HYPERPARAMETERS,
    AdvantageOracle,
    DQNAdvantageOracle,
    PartialReturnTeacher,
    RegretTeacher,
    train_dqn_oracle,
)
from rlhf.types import TabularMDP

__all__ = [
    "ENV_DEFAULT_METHODS",
    "PPO_DEFAULTS",
    "EnvOnlineSettings",
    "QNetworkOracle",
    "is_tabular_env",
    "load_advantage_oracle",
    "rollout_return",
    "run_env_method_seed",
    "run_env_online",
]

ENV_DEFAULT_METHODS: tuple[str, ...] = (
    "uniform_partial_return",
    "disagreement_partial_return",
    "uniform_regret",
    "regret_aware_regret",
    "greedy_advantage_uniform",
)
PPO_DEFAULTS: dict[str, Any] = {
    "n_steps": 32, "batch_size": 256, "n_epochs": 20, "gamma": 0.98, "gae_lambda": 0.8,
    "ent_coef": 0.0, "learning_rate": 1e-3,
}  # fmt: skip
"""PPO's settings in ``benchmarks/peers/run_imitation.py`` (its defaults), so both sides train the same agent."""
EVAL_SEED = 10_000
RESULT_VERSION = 1


def is_tabular_env(env_id: str) -> bool:
    """Whether ``gym.make(env_id).unwrapped`` is a :class:`~rlhf.types.TabularMDP` (exact evaluation);
    False for an unknown id too (the tabular experiment then names the problem)."""
    try:
        env = gym.make(env_id)
    except gym.error.Error:
        return True
    return isinstance(env.unwrapped, TabularMDP)


@dataclass(frozen=True)
class EnvOnlineSettings:
    """Everything that defines a run (``config.json``; a rerun must match). Defaults follow the peer
    benchmark's imitation run: 6 rounds (imitation's 5 iterations + its initial round), 10 % of the
    queries in round 0, hyperbolic schedule, L = 3, PPO with :data:`PPO_DEFAULTS` on 8 envs,
    3,000 agent steps per round."""

    env_id: str
    queries: int
    seeds: tuple[int, ...]
    methods: tuple[str, ...] = ENV_DEFAULT_METHODS
    teacher: Literal["regret", "partial_return"] = "regret"
    oracle_dir: str | None = None
    oracle_timesteps: int | None = None
    """Training steps of a DQN oracle trained here (no ``oracle_dir``; default the zoo's)."""
    n_rounds: int = 6
    schedule: QuerySchedule = "hyperbolic"
    initial_fraction: float = 0.1
    oversampling: int = 4
    epsilon: float = 0.1
    segment_length: int = 3
    n_members: int = 3
    hidden_sizes: tuple[int, ...] = (64, 64)
    first_round_epochs: int = 200
    epochs_per_round: int = 50
    agent: Literal["ppo", "dqn"] = "ppo"
    agent_steps: int = 3000
    """Agent env steps per round (every round, round 0 included, as imitation)."""
    n_envs: int = 8
    ppo: dict[str, Any] = field(default_factory=lambda: dict(PPO_DEFAULTS))
    eval_episodes: int = 10
    gamma: float = 0.99
    """Discount of the regret learner's Ṽ*."""

    def __post_init__(self) -> None:
        ints = ("queries", "n_rounds", "oversampling", "segment_length", "n_members", "first_round_epochs",
                "epochs_per_round", "n_envs", "eval_episodes")  # fmt: skip
        for name in ints:
            if int(getattr(self, name)) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(self, name)}"
                )
        if not self.seeds:
            raise ValueError("--seeds: expected at least one seed")
        if self.agent_steps < 0:
            raise ValueError(f"--agent-steps: expected an integer >= 0, got {self.agent_steps}")
        if self.teacher not in ("regret", "partial_return"):
            raise ValueError(f"--teacher: expected 'regret' or 'partial_return', got {self.teacher!r}")
        if self.agent not in ("ppo", "dqn"):
            raise ValueError(f"--agent: expected 'ppo' or 'dqn', got {self.agent!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"--schedule: expected one of {SCHEDULES}, got {self.schedule!r}")
        if not 0 <= self.epsilon <= 1 or not 0 <= self.initial_fraction <= 1:
            raise ValueError(
                f"--epsilon and --initial-fraction: expected values in [0, 1], got {self.epsilon}, "
                f"{self.initial_fraction}"
            )
        if len(set(self.methods)) != len(self.methods) or not self.methods:
            raise ValueError(f"--methods: expected distinct method names, got {list(self.methods)}")
        for m in self.methods:
            selector, model = parse_method(m)
            if model == "partial_return" and selector == "regret_aware":
                raise ValueError(
                    f"--methods: {m!r}: regret-aware selection needs regret logits, which a partial-return "
                    "r̂ has no A*_r̂ for without a transition model; use regret_aware_regret or "
                    "greedy_advantage_regret_aware"
                )


# --------------------------------------------------------------------------- oracle


@dataclass(frozen=True, eq=False)
class QNetworkOracle:
    """``A*(o, a) = Q(o, a) − max_a' Q(o, a')`` of an MLP Q-network stored as plain arrays (the
    ``peers.q_mlp`` folders of ``benchmarks/peers/train_oracles.py``): an
    :class:`~rlhf.teachers.AdvantageOracle` and, greedy on ``Q``, a policy (``predict``)."""

    weights: tuple[NDArray[np.float32], ...]
    biases: tuple[NDArray[np.float32], ...]
    info: dict[str, Any]

    def q_values(self, observations: Any) -> NDArray[np.float64]:
        """``(n, A)`` for observations ``(n, *shape)`` (flattened)."""
        obs = np.asarray(observations, dtype=np.float32)
        x = obs.reshape(obs.shape[0], -1)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w + b
            if i < len(self.weights) - 1:
                x = np.maximum(x, 0.0)
        return np.asarray(x, dtype=np.float64)

    def transition_advantages(self, segments: RolloutSegments) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(o_t, a_t)``; 0 where absorbing."""
        n, length = segments.actions.shape
        q = self.q_values(segments.observations[:, :-1].reshape(n * length, *segments.observation_shape))
        adv = (q - q.max(axis=1, keepdims=True))[np.arange(n * length), segments.actions.reshape(-1)]
        return np.where(segments.absorbing, 0.0, adv.reshape(n, length))

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[NDArray[np.int64], Any]:
        obs = np.asarray(observation)
        single = obs.ndim == 1
        actions = np.argmax(self.q_values(obs[None] if single else obs), axis=1).astype(np.int64)
        return (actions.reshape(()) if single else actions), state


def _load_q_network(folder: Path, env: gym.Env[Any, Any]) -> QNetworkOracle:
    where = folder / "oracle.json"
    desc = read_json(where)
    if not isinstance(desc, dict) or desc.get("format") != "peers.q_mlp" or desc.get("format_version") != 1:
        raise ValueError(f"{where}: not a peers.q_mlp oracle (format_version 1)")
    hidden = desc.get("hidden")
    if desc.get("activation") != "relu" or not isinstance(hidden, list):
        raise ValueError(f"{where}: expected a relu MLP with a 'hidden' list, got {desc.get('activation')!r}")
    arrays = read_npz(folder / "q_net.npz", kinds=frozenset("f"))
    n_layers = len(hidden) + 1
    try:
        weights = tuple(np.asarray(arrays[f"w{i}"], np.float32) for i in range(n_layers))
        biases = tuple(np.asarray(arrays[f"b{i}"], np.float32) for i in range(n_layers))
    except KeyError as e:
        raise ValueError(f"{folder / 'q_net.npz'}: array {e} missing for hidden {hidden}") from None
    dims = [int(np.prod(env.observation_space.shape or (1,)))] + [int(h) for h in hidden]
    dims.append(discrete_actions(env.action_space))
    for i, (w, b) in enumerate(zip(weights, biases)):
        if w.shape != (dims[i], dims[i + 1]) or b.shape != (dims[i + 1],) or not np.isfinite(w).all():
            raise ValueError(
                f"{folder / 'q_net.npz'}: layer {i} is {w.shape}/{b.shape}, expected {(dims[i], dims[i + 1])} "
                "(the env's observation and action sizes)"
            )
    return QNetworkOracle(weights, biases, desc)


def load_advantage_oracle(folder: str | Path, env: gym.Env[Any, Any]) -> AdvantageOracle:
    """The oracle in ``folder``: ``oracle.json`` + ``q_net.npz`` (``peers.q_mlp``) or a
    :func:`~rlhf.teachers.train_dqn_oracle` folder (``config.json`` + ``model.zip``; SB3 files may
    hold pickles: only folders you trust).

    Raises:
        ValueError: neither, or files that do not fit ``env`` (one line naming the file).
    """
    path = Path(folder)
    if (path / "oracle.json").is_file():
        return _load_q_network(path, env)
    if (path / "config.json").is_file():
        return DQNAdvantageOracle.load(path, device="cpu")
    raise ValueError(
        f"--oracle {path}: no oracle.json (peers.q_mlp) or config.json (train_dqn_oracle) in the folder"
    )


def _oracle(s: EnvOnlineSettings, env: gym.Env[Any, Any], out: Path) -> AdvantageOracle:
    if s.oracle_dir is not None:
        return load_advantage_oracle(s.oracle_dir, env)
    hyper = None
    if (
        s.oracle_timesteps is not None and s.env_id in DQN_HYPERPARAMETERS
    ):  # a short budget starts learning early
        hyper = {k: v for k, v in DQN_HYPERPARAMETERS[s.env_id].items() if k != "n_timesteps"}
        hyper["learning_starts"] = min(int(hyper.get("learning_starts", 0)), s.oracle_timesteps // 2)
    return train_dqn_oracle(
        s.env_id, out / "oracle", seed=0, total_timesteps=s.oracle_timesteps, hyperparameters=hyper,
        n_eval_episodes=s.eval_episodes, device="cpu", n_checkpoints=10,
    )  # fmt: skip


# --------------------------------------------------------------------------- one loop


def rollout_return(env_id: str, policy: PolicyPredictor | None, episodes: int, seed: int = 0) -> float:
    """Mean undiscounted true return over ``episodes`` episodes, reset seeds ``EVAL_SEED + i``;
    ``policy`` deterministic, or ``None``: uniformly random actions (action space seeded ``seed``)."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    totals = []
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        total, done = 0.0, False
        while not done:
            action = (
                env.action_space.sample() if policy is None else policy.predict(obs, deterministic=True)[0]
            )
            obs, r, term, trunc, _ = env.step(int(np.asarray(action).reshape(())))
            total += float(r)
            done = bool(term or trunc)
        totals.append(total)
    return float(np.mean(totals))


def _learner(model: str, env: gym.Env[Any, Any], s: EnvOnlineSettings, seed: int) -> NeuralLearner:
    kw: dict[str, Any] = {
        "hidden_sizes": s.hidden_sizes,
        "n_members": s.n_members,
        "seed": seed,
        "device": "cpu",
    }
    if model == "partial_return":
        return NeuralRewardLearner(env.observation_space, env.action_space, **kw)
    if model == "regret":
        return NeuralRegretLearner(env.observation_space, env.action_space, gamma=s.gamma, **kw)
    return NeuralAdvantageLearner(env.observation_space, env.action_space, **kw)


def _agent(model: str, s: EnvOnlineSettings, seed: int) -> ImprovableAgent:
    if model == "greedy_advantage":
        return GreedyNeuralAgent()
    venv = make_vec_env(s.env_id, n_envs=s.n_envs, seed=seed)
    if s.agent == "ppo":
        from stable_baselines3 import PPO

        return SB3RewardAgent(venv, lambda v: PPO("MlpPolicy", v, seed=seed, device="cpu", **s.ppo))
    from stable_baselines3 import DQN

    hyper = {k: v for k, v in DQN_HYPERPARAMETERS.get(s.env_id, {}).items() if k != "n_timesteps"}
    return SB3RewardAgent(venv, lambda v: DQN("MlpPolicy", v, seed=seed, device="cpu", **hyper))


def run_env_method_seed(
    s: EnvOnlineSettings,
    method: str,
    seed: int,
    folder: Path,
    oracle: AdvantageOracle | None,
    verbose: int = 0,
) -> dict[str, Any]:
    """One loop: curve, per-round records, wall and CPU seconds; cached in ``folder/result.json``."""
    key = {"version": RESULT_VERSION, "settings": _jsonable(s), "method": method, "seed": seed}
    cached = folder / "result.json"
    if cached.is_file():
        stored = read_json(cached)
        if isinstance(stored, dict) and stored.get("key") == key:
            return dict(stored["result"])
    selector, model = parse_method(method)
    env = gym.make(s.env_id)
    teacher = RegretTeacher(oracle=oracle) if oracle is not None else PartialReturnTeacher()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        loop = OnlineLoop(
            env, teacher,
            NeuralEnsemble(_learner(model, env, s, seed), first_round_epochs=s.first_round_epochs,
                           epochs_per_round=s.epochs_per_round),
            _agent(model, s, seed), make_selector(selector),
            n_rounds=s.n_rounds, schedule=s.schedule, initial_fraction=s.initial_fraction,
            oversampling=s.oversampling, segment_length=s.segment_length, epsilon=s.epsilon,
            agent_steps=0 if model == "greedy_advantage" else s.agent_steps, pairing="random",
            evaluate=lambda policy: rollout_return(s.env_id, policy, s.eval_episodes),
            run_dir=folder, seed=seed, settings={"method": method, "experiment": _jsonable(s)},
            logger=configure(str(folder / "logs"), ["csv", "tensorboard"] + (["stdout"] if verbose else [])),
        )  # fmt: skip
        loop.learn(s.queries)
    finally:
        torch.set_num_threads(threads)
    result = {
        "curve": [[q, v] for q, v in loop.curve],
        "rounds": loop.records(),
        "teacher_pairs": loop.teacher_pairs,
        "wall_seconds": time.perf_counter() - wall,
        "cpu_seconds": time.process_time() - cpu,
    }
    write_json(cached, {"key": key, "result": result})
    return result


def _jsonable(s: EnvOnlineSettings) -> dict[str, Any]:
    d = asdict(s)
    d["seeds"], d["methods"], d["hidden_sizes"] = list(s.seeds), list(s.methods), list(s.hidden_sizes)
    return d


# --------------------------------------------------------------------------- many loops


def _first_reaching(curve: Sequence[Sequence[float]], threshold: float) -> int | None:
    return next((int(q) for q, v in curve if v >= threshold), None)


def _summary(
    s: EnvOnlineSettings, per_seed: dict[str, list[dict[str, Any]]], refs: dict[str, float]
) -> dict[str, Any]:
    results = aggregate(s.env_id, s.queries, per_seed)
    for method, runs in per_seed.items():
        results["methods"][method].update(
            wall_seconds=float(np.mean([r["wall_seconds"] for r in runs])),
            cpu_seconds=float(np.mean([r["cpu_seconds"] for r in runs])),
            queries_to_90=[_first_reaching(r["curve"], refs["threshold_90"]) for r in runs],
            per_seed_final_return=[r["curve"][-1][1] for r in runs],
            seeds=list(s.seeds),
        )
    return {**results, "library": "rlhf", **refs, "teacher": s.teacher}


def run_env_online(
    s: EnvOnlineSettings,
    out: Path,
    *,
    command: str = "online",
    verbose: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every (method, seed) loop into ``out`` (resumable), then ``results.json`` (issue 11's schema plus
    ``oracle_return``, ``random_return``, ``threshold_90`` and per method ``wall_seconds``,
    ``cpu_seconds``, ``queries_to_90``), ``curves.json`` and ``curves.png``."""
    try:
        env = gym.make(s.env_id)
    except gym.error.Error as e:
        raise ValueError(f"--env {s.env_id}: {str(e).splitlines()[0]}") from None
    discrete_actions(env.action_space, f"--env {s.env_id}")
    ObservationEncoder.from_space(env.observation_space)
    if s.oracle_dir is not None:
        load_advantage_oracle(s.oracle_dir, env)  # refuse a bad oracle before claiming the folder
    with run_folder(out, command) as rf:
        stored = out / "config.json"
        config = {"settings": _jsonable(s)}
        if stored.is_file():
            old = read_json(stored)
            if isinstance(old, dict) and old.get("settings") not in (None, config["settings"]):
                raise ValueError(
                    f"--out {out}: holds a run with other settings; use another --out or the same flags"
                )
        rf.write_config(config)
        oracle = _oracle(s, env, out)
        if not isinstance(oracle, PolicyPredictor):
            raise ValueError(
                f"the oracle {type(oracle).__name__} has no predict(); it cannot set the 90 % mark"
            )
        r_oracle = rollout_return(s.env_id, oracle, s.eval_episodes)
        r_random = rollout_return(s.env_id, None, s.eval_episodes, seed=12345)
        refs = {"oracle_return": r_oracle, "random_return": r_random,
                "threshold_90": r_random + 0.9 * (r_oracle - r_random)}  # fmt: skip
        per_seed: dict[str, list[dict[str, Any]]] = {}
        for method in s.methods:
            for seed in s.seeds:
                folder = out / "loops" / method / f"seed_{seed}"
                res = run_env_method_seed(
                    s, method, seed, folder, oracle if s.teacher == "regret" else None, verbose
                )
                per_seed.setdefault(method, []).append(res)
                if progress is not None:
                    progress(
                        f"{method} seed {seed}: final true return {res['curve'][-1][1]:.1f} ({res['wall_seconds']:.0f} s)"
                    )
        results = _summary(s, per_seed, refs)
        write_json(out / "results.json", results)
        write_json(out / "curves.json", {m: {"seeds": list(s.seeds), "runs": r} for m, r in per_seed.items()})
        plot_curves(
            per_seed, out / "curves.png", f"{s.env_id}: {s.teacher} teacher, {len(s.seeds)} seed(s)",
            clip=None, threshold=(refs["threshold_90"], f"90 % of the oracle ({refs['threshold_90']:.0f})"),
            ylabel=f"true return ({s.eval_episodes} episodes)",
        )  # fmt: skip
    return results
