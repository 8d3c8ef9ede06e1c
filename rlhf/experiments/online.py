"""The online-loop experiment (issue 11): query selectors × preference models on a tabular env, with
exact evaluation, several seeds, curves of true (scaled) return against queries used.

A **method** is a name ``<selector>_<model>`` or ``greedy_advantage_<selector>``:

* selectors (:mod:`rlhf.queries`): ``uniform``, ``disagreement`` (imitation's ensemble variance),
  ``regret_aware`` (BALD with regret logits), ``mutual_information`` (BALD with the fitted model's);
* models: ``partial_return`` (linear r̂, Eq. 2, :class:`~rlhf.learners.PartialReturnLearner`),
  ``regret`` (linear r̂ under the regret model with V*_r̂ exact, :class:`~rlhf.learners.ExactRegretLearner`)
  — both acted on by planning (greedy on ``A*_r̂``) — and ``greedy_advantage`` (Â* as a free table,
  :class:`~rlhf.learners.AdvantageLearner`, acted on by greedy Â*).

Every (method, seed) is one :class:`~rlhf.loop.OnlineLoop` in ``out/loops/<method>/seed_<s>/`` (its
labels, ``progress.csv`` and TensorBoard events); a finished loop's ``result.json`` is reused on a
rerun, an unfinished one resumes from its labels. ``true_return`` is the **scaled return** of the
agent's policy under the true reward (SPEC §5: 1 optimal, 0 uniform random), evaluated exactly.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.logger import configure

from rlhf.evaluation import PolicyEvaluator
from rlhf.experiments.runner import run_folder
from rlhf.io import read_json, write_json
from rlhf.learners import AdvantageLearner, ExactRegretLearner, PartialReturnLearner, PreferenceLearner
from rlhf.loop import SCHEDULES, OnlineLoop, QuerySchedule
from rlhf.online_tabular import GreedyAgent, TabularEnsemble
from rlhf.plotting import pyplot, save_figure
from rlhf.policies import TabularPolicy
from rlhf.queries import SELECTORS, make_selector
from rlhf.rollouts import PolicyPredictor, StartStateEnv, projected_scaled_return
from rlhf.teachers import PartialReturnTeacher, RegretTeacher, TabularAdvantageOracle, Teacher
from rlhf.types import TabularMDP, as_tabular_mdp

__all__ = [
    "DEFAULT_METHODS",
    "MODELS",
    "OnlineSettings",
    "aggregate",
    "parse_method",
    "plot_curves",
    "run_method_seed",
    "run_online",
]

MODELS: tuple[str, ...] = ("partial_return", "regret", "greedy_advantage")
DEFAULT_METHODS: tuple[str, ...] = (
    "uniform_partial_return",
    "disagreement_partial_return",
    "uniform_regret",
    "disagreement_regret",
    "regret_aware_regret",
    "greedy_advantage_uniform",
    "greedy_advantage_regret_aware",
)
RESULT_VERSION = 1
HUMAN_NEEDS_QUEUE = "--teacher human: name the study database people answer through with --queue DB"


def parse_method(name: str) -> tuple[str, str]:
    """``(selector, model)`` of a method name (module docstring).

    Raises:
        ValueError: a name that is no selector × model combination.
    """
    prefix = "greedy_advantage_"
    if name.startswith(prefix) and name[len(prefix) :] in SELECTORS:
        return name[len(prefix) :], "greedy_advantage"
    for model in ("partial_return", "regret"):
        selector = name.removesuffix(f"_{model}")
        if name.endswith(f"_{model}") and selector in SELECTORS:
            return selector, model
    examples = ", ".join(DEFAULT_METHODS[:3])
    raise ValueError(
        f"--methods: {name!r} is not <selector>_<model> or greedy_advantage_<selector> with selector in "
        f"{SELECTORS} and model in ('partial_return', 'regret') (e.g. {examples})"
    )


@dataclass(frozen=True)
class OnlineSettings:
    """Everything that defines a run (stored in ``config.json``; a rerun must match it)."""

    env_id: str
    queries: int
    seeds: tuple[int, ...]
    methods: tuple[str, ...] = DEFAULT_METHODS
    teacher: Literal["regret", "partial_return", "human"] = "regret"
    """A noiseless synthetic teacher, or ``"human"``: the teacher is passed to :func:`run_online`
    (a :class:`~rlhf.teachers.QueueTeacher`, people answering through a queue)."""
    n_rounds: int = 8
    schedule: QuerySchedule = "hyperbolic"
    initial_fraction: float = 0.25
    n_members: int = 4
    oversampling: int = 8
    epsilon: float = 0.3
    segment_length: int = 3
    steps_per_round: dict[str, int] = field(
        default_factory=lambda: {"partial_return": 300, "regret": 150, "greedy_advantage": 300}
    )
    first_round_steps: int = 500
    gamma: float = 0.999
    active_first_round: bool = False

    def __post_init__(self) -> None:
        if self.queries < 1:
            raise ValueError(f"--queries: expected an integer >= 1, got {self.queries}")
        if not self.seeds:
            raise ValueError("--seeds: expected at least one seed")
        if self.teacher not in ("regret", "partial_return", "human"):
            raise ValueError(
                f"--teacher: expected 'regret', 'partial_return' or 'human', got {self.teacher!r}"
            )
        if self.schedule not in SCHEDULES:
            raise ValueError(f"--schedule: expected one of {SCHEDULES}, got {self.schedule!r}")
        if self.n_rounds < 1 or self.n_members < 1 or self.oversampling < 1:
            raise ValueError(
                f"--n-rounds, --n-members and --oversampling must be >= 1, got {self.n_rounds}, "
                f"{self.n_members}, {self.oversampling}"
            )
        if not 0 <= self.epsilon <= 1:
            raise ValueError(f"--epsilon: expected a probability in [0, 1], got {self.epsilon}")
        if len(set(self.methods)) != len(self.methods) or not self.methods:
            raise ValueError(f"--methods: expected distinct method names, got {list(self.methods)}")
        for m in self.methods:
            parse_method(m)


# --------------------------------------------------------------------------- one loop


def tabular_env(env_id: str) -> tuple[gym.Env[Any, Any], TabularMDP]:
    """``gym.make(env_id)`` and its tabular MDP (``env.unwrapped``), checked.

    Raises:
        ValueError: an unknown id, or an env without the tabular arrays exact evaluation needs or
            without same-start resets.
    """
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        raise ValueError(f"--env: {e}") from None
    base = env.unwrapped
    if not isinstance(base, TabularMDP) or not isinstance(base, StartStateEnv):
        raise ValueError(
            f"--env {env_id}: the online experiment needs a tabular env (transition_matrix, feature_matrix, "
            "terminal_mask, initial_state_dist, start_state_options) for exact evaluation; "
            "delivery_env/Delivery-v0 is one"
        )
    return env, base


def _learner_factory(
    model: str, mdp: TabularMDP, s: OnlineSettings
) -> Callable[[int], PreferenceLearner[Any]]:
    steps = s.steps_per_round[model]
    if model == "partial_return":
        return lambda seed: PartialReturnLearner(
            mdp, features="reward", seed=seed, init_std=0.5, n_steps=steps
        )
    if model == "regret":
        return lambda seed: ExactRegretLearner(
            mdp, features="reward", gamma=s.gamma, seed=seed, init_std=0.5, n_steps=steps
        )
    return lambda seed: AdvantageLearner(mdp, seed=seed, init_std=0.1, n_steps=steps)


def _teacher(s: OnlineSettings, mdp: TabularMDP) -> RegretTeacher | PartialReturnTeacher:
    if s.teacher == "human":
        raise ValueError(HUMAN_NEEDS_QUEUE)
    if s.teacher == "regret":
        return RegretTeacher(oracle=TabularAdvantageOracle.from_mdp(as_tabular_mdp(mdp), s.gamma))
    return PartialReturnTeacher()


def _evaluator(env: gym.Env[Any, Any], mdp: TabularMDP, gamma: float) -> Callable[[PolicyPredictor], float]:
    ev = PolicyEvaluator.from_mdp(as_tabular_mdp(mdp), gamma)

    def evaluate(policy: PolicyPredictor) -> float:
        if isinstance(policy, TabularPolicy):
            return float(ev.scaled_return(policy.probabilities))
        return projected_scaled_return(policy, env, gamma=gamma, evaluator=ev)

    return evaluate


def run_method_seed(
    s: OnlineSettings, method: str, seed: int, folder: Path, verbose: int = 0, teacher: Teacher | None = None
) -> dict[str, Any]:
    """One loop: its per-round records (curve, timings); cached in ``folder/result.json``. ``teacher``
    replaces the synthetic one of ``s.teacher`` (required for ``"human"``)."""
    key = {"version": RESULT_VERSION, "settings": _jsonable(s), "method": method, "seed": seed}
    cached = folder / "result.json"
    if cached.is_file():
        stored = read_json(cached)
        if isinstance(stored, dict) and stored.get("key") == key:
            return dict(stored["result"])
    selector, model = parse_method(method)
    env, mdp = tabular_env(s.env_id)
    ensemble = TabularEnsemble(
        _learner_factory(model, mdp, s),
        n_members=s.n_members,
        seed=seed,
        first_round_steps=s.first_round_steps,
        gamma=s.gamma,
    )
    loop = OnlineLoop(
        env,
        _teacher(s, mdp) if teacher is None else teacher,
        ensemble,
        GreedyAgent(seed=seed),
        make_selector(selector),
        n_rounds=s.n_rounds,
        schedule=s.schedule,
        initial_fraction=s.initial_fraction,
        oversampling=s.oversampling,
        segment_length=s.segment_length,
        epsilon=s.epsilon,
        active_first_round=s.active_first_round,
        evaluate=_evaluator(env, mdp, s.gamma),
        run_dir=folder,
        seed=seed,
        settings={"method": method, "experiment": _jsonable(s)},
        logger=configure(str(folder / "logs"), ["csv", "tensorboard"] + (["stdout"] if verbose else [])),
    )
    loop.learn(s.queries)
    result = {
        "curve": [[q, v] for q, v in loop.curve],
        "rounds": loop.records(),
        "teacher_pairs": loop.teacher_pairs,
    }
    write_json(cached, {"key": key, "result": result})
    return result


def _jsonable(s: OnlineSettings) -> dict[str, Any]:
    d = asdict(s)
    d["seeds"], d["methods"] = list(s.seeds), list(s.methods)
    return d


# --------------------------------------------------------------------------- many loops


def aggregate(env_id: str, queries: int, per_seed: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """``results.json``: per method the final scaled return's mean and std over seeds and the mean curve
    ``[[queries_used, mean true_return], ...]`` (every seed shares the schedule)."""
    methods: dict[str, Any] = {}
    for method, runs in per_seed.items():
        values = np.array([[v for _, v in r["curve"]] for r in runs], dtype=np.float64)
        x = [int(q) for q, _ in runs[0]["curve"]]
        methods[method] = {
            "true_return": float(values[:, -1].mean()),
            "true_return_std": float(values[:, -1].std()),
            "curve": [[q, float(v)] for q, v in zip(x, values.mean(axis=0))],
        }
    return {"env": env_id, "queries": int(queries), "methods": methods}


def plot_curves(
    per_seed: dict[str, list[dict[str, Any]]],
    path: Path,
    title: str,
    *,
    clip: tuple[float, float] | None = (-1.0, 1.0),
    threshold: tuple[float, str] = (0.9, "near-optimal (0.9)"),
    ylabel: str = "scaled return (true reward, exact; clipped to [−1, 1])",
) -> Path:
    """Mean return against queries used, with a band of ± one standard deviation over seeds (scaled
    returns clipped to ``clip`` by default; ``threshold`` drawn as a dotted line)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 5))
    for method, runs in per_seed.items():
        values = np.array([[v for _, v in r["curve"]] for r in runs], dtype=np.float64)
        if clip is not None:
            values = np.clip(values, *clip)
        x = np.array([q for q, _ in runs[0]["curve"]], dtype=np.float64)
        mean, std = values.mean(axis=0), values.std(axis=0)
        (line,) = ax.plot(x, mean, marker=".", label=f"{method} (n={len(runs)})")
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.15)
    ax.axhline(threshold[0], color="gray", linestyle=":", linewidth=1, label=threshold[1])
    ax.set_xlabel("queries used")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return save_figure(fig, path)


def run_online(
    s: OnlineSettings,
    out: Path,
    *,
    command: str = "online",
    verbose: int = 0,
    progress: Callable[[str], None] | None = None,
    teacher: Teacher | None = None,
) -> dict[str, Any]:
    """Every (method, seed) loop into ``out`` (resumable), then ``results.json``, ``curves.json``
    (per-seed curves and round timings) and ``curves.png``. Returns the ``results.json`` content.
    ``teacher`` replaces the synthetic teacher of ``s.teacher`` in every loop (``"human"``: a
    :class:`~rlhf.teachers.QueueTeacher`)."""
    tabular_env(s.env_id)  # refuse a bad env before claiming the folder
    if s.teacher == "human" and teacher is None:
        raise ValueError(HUMAN_NEEDS_QUEUE)
    with run_folder(out, command) as rf:
        config = {"settings": _jsonable(s)}
        stored = out / "config.json"
        if stored.is_file():
            old = read_json(stored)
            if isinstance(old, dict) and old.get("settings") not in (None, config["settings"]):
                raise ValueError(
                    f"--out {out}: holds a run with other settings; use another --out or the same flags"
                )
        rf.write_config(config)
        per_seed: dict[str, list[dict[str, Any]]] = {}
        for method in s.methods:
            for seed in s.seeds:
                folder = out / "loops" / method / f"seed_{seed}"
                res = run_method_seed(s, method, seed, folder, verbose, teacher)
                per_seed.setdefault(method, []).append(res)
                if progress is not None:
                    progress(f"{method} seed {seed}: final scaled return {res['curve'][-1][1]:.3f}")
        results = aggregate(s.env_id, s.queries, per_seed)
        write_json(out / "results.json", results)
        write_json(out / "curves.json", {m: {"seeds": list(s.seeds), "runs": r} for m, r in per_seed.items()})
        plot_curves(per_seed, out / "curves.png", f"{s.env_id}: {s.teacher} teacher, {len(s.seeds)} seed(s)")
    return results


def queries_to_reach(curve: Sequence[Sequence[float]], threshold: float = 0.9) -> int | None:
    """Queries used at the first round whose scaled return is ≥ ``threshold`` (None if never)."""
    for q, v in curve:
        if v >= threshold:
            return int(q)
    return None
