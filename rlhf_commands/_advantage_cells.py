"""Shared pieces of the Â* experiments (``absorbing``, ``advantage-vs-reward``, ``shaping``).

One *advantage cell* learns Â* (a free ``(S, A)`` table, partial-return form, :class:`rlhf.learners.AdvantageLearner`)
from regret-labelled preferences on one MDP and scores its three uses (greedy Â*, Â* as reward,
shifted Â* as reward; :mod:`rlhf.experiments.advantage`). ``absorbing`` and ``advantage-vs-reward``
run the same cell function, so a cell with absorbing transitions included is the same work in both
(each command keeps its own run folder: one command's folder is refused to the other).

The three commands also share their common flags (:class:`MdpFlags`, :class:`RunFlags`,
:class:`AdvantageArgs`), config.json (:func:`run_config`) and the run-and-write-outputs step
(:func:`run_and_report`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from rlhf.experiments.advantage import ADVANTAGE_USES, max_advantage, score_advantage
from rlhf.experiments.runner import run_cells, run_folder
from rlhf.io import write_json
from rlhf_commands._learn import cell_dataset_seed, stable_seed
from rlhf_commands._mdps import build_mdp, evaluator_for, folder_specs, generator_specs
from rlhf_commands._run import pick

LABEL_KINDS: tuple[str, ...] = ("noiseless", "stochastic")
DEFAULT_SIZES: tuple[int, ...] = (300, 1000, 3000, 10000, 30000, 100000)
DEFAULT_N_MDPS = 90
ADVANTAGE_CELL_VERSION = 2
"""Bump when the meaning of an advantage cell changes, so old records are not reused.

Version 2 stores the learner's resolved hyper-parameters in the cell (version 1 stored ``None`` for
"the learner's default", so cells computed before and after a change of those defaults shared keys)."""

USE_LABELS: dict[str, str] = {
    "greedy_advantage": "greedy Â*",
    "advantage_as_reward": "greedy Q*_{r=Â*}",
    "shifted_advantage_as_reward": "greedy Q*_{r=shifted Â*}",
}


# The flags of the three commands are split into three dataclasses so that a command's ``Args`` can
# inherit them in their --help / config.json order: MDP flags first, the command's own, then run flags
# (dataclass fields follow the reverse MRO, so ``class Args(RunFlags, Own, MdpFlags)``). A command
# redefines a field (same default) where its help text differs; the field keeps its place.


@dataclass
class MdpFlags:
    """Which MDPs an Â* experiment runs on."""

    n_mdps: int | None = None
    """Number of generated random MDPs (board seeds --seed, --seed + 1, …; default 90, fewer with
    --quick); ignored with --mdps."""
    seed: int = 0
    """First board seed, and the seed of every dataset draw and learner initialisation."""
    mdps: Path | None = None
    """Folder of MDP JSON files (e.g. ../shared/data/reference_mdps) instead of generated boards."""
    mdp_limit: int | None = None
    """Use only the first N MDPs of --mdps (default all; as many as --quick's MDPs with --quick)."""


@dataclass
class DatasetFlags:
    """The preference datasets and the Â* learner of ``absorbing`` and ``advantage-vs-reward``."""

    sizes: tuple[int, ...] | None = None
    """Dataset sizes (number of preference pairs; default 300 1000 3000 10000 30000 100000, smaller
    with --quick)."""
    labels: tuple[Literal["noiseless", "stochastic"], ...] | None = None
    """Kinds of synthetic regret labels (default noiseless stochastic; noiseless with --quick)."""
    n_steps: int | None = None
    """Optimisation steps of the Â* learner (default: AdvantageLearner's, 1000 full-batch Adam steps)."""
    learning_rate: float | None = None
    """Adam step size of the Â* learner (default: AdvantageLearner's for a table, currently 0.05)."""


@dataclass
class RunFlags:
    """Discount, device, run folder and execution of an Â* experiment."""

    gamma: float = 0.999
    """Discount of the labels' A* and of the evaluation (the reference uses 0.999)."""
    device: str = "auto"
    """Torch device of the learner: auto (CUDA if available), cpu or cuda."""
    out: Path | None = None
    """Run folder (default runs/<command>, or runs/<command>-quick with --quick). Reruns resume."""
    backend: Literal["process", "serial", "ray"] = "process"
    """Where cells run: a local process pool, this process, or Ray."""
    workers: int | None = None
    """Parallel workers (default: all CPUs)."""
    quick: bool = False
    """A small version for tests and CI (flags given explicitly win)."""
    progress: bool = True
    """Show a progress bar."""


@dataclass
class AdvantageArgs(RunFlags, DatasetFlags, MdpFlags):
    """The flags shared by ``absorbing`` and ``advantage-vs-reward``."""


def mdp_specs(n_mdps: int, seed: int, mdps: Path | None, mdp_limit: int | None) -> list[dict[str, Any]]:
    """Generated boards (seeds ``seed …``) or the ``*.json`` MDPs of a folder (first ``mdp_limit``)."""
    if mdps is not None:
        return folder_specs(mdps, mdp_limit)
    return generator_specs(n_mdps, seed)


def quick_specs(args: MdpFlags, quick: bool, quick_n_mdps: int) -> list[dict[str, Any]]:
    """:func:`mdp_specs` of the flags; with ``quick`` ``quick_n_mdps`` MDPs unless --n-mdps / --mdp-limit
    say otherwise."""
    n_mdps = pick(args.n_mdps, quick, default=DEFAULT_N_MDPS, quick_default=quick_n_mdps)
    if n_mdps < 1:
        raise ValueError(f"--n-mdps: expected at least 1, got {n_mdps}")
    limit = pick(args.mdp_limit, quick, default=None, quick_default=quick_n_mdps)
    return mdp_specs(n_mdps, args.seed, args.mdps, limit)


def run_config(
    experiment: str, args: Any, resolved: dict[str, Any], specs: list[dict[str, Any]]
) -> dict[str, Any]:
    """config.json of a run: the flags as given, the values ``--quick`` resolved them to, the MDPs used."""
    return {
        "experiment": experiment,
        **{k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(args).items()},
        "resolved": resolved,
        "mdps_used": [s["name"] for s in specs],
    }


def default_out(args: RunFlags, experiment: str) -> Path:
    """--out, or ``runs/<experiment>`` (``runs/<experiment>-quick`` with --quick)."""
    return args.out or Path(f"runs/{experiment}-quick" if args.quick else f"runs/{experiment}")


def resolve_advantage_run(
    args: AdvantageArgs,
    experiment: str,
    arms: Sequence[bool],
    *,
    quick_n_mdps: int,
    quick_sizes: tuple[int, ...],
    quick_n_steps: int,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], Path, dict[str, Any]]:
    """Validate the flags and list the advantage cells: every (MDP, size, labels, include_absorbing in arms).

    ``--quick`` uses ``quick_n_mdps`` MDPs, ``quick_sizes``, noiseless labels and ``quick_n_steps``
    learner steps, each unless the flag is given explicitly.

    Returns:
        ``(specs, cells, out, config)``.
    """
    labels: tuple[str, ...]
    n_steps: int | None
    sizes = pick(args.sizes, args.quick, default=DEFAULT_SIZES, quick_default=quick_sizes)
    labels = pick(args.labels, args.quick, default=LABEL_KINDS, quick_default=("noiseless",))
    n_steps = pick(args.n_steps, args.quick, default=None, quick_default=quick_n_steps)
    sizes = check_common(sizes, labels, args.gamma)
    if n_steps is not None and n_steps < 1:
        raise ValueError(f"--n-steps: expected at least 1 step, got {n_steps}")
    specs = quick_specs(args, args.quick, quick_n_mdps)
    learner = learner_settings(n_steps, args.learning_rate)
    cells = [
        advantage_cell(
            spec,
            size,
            kind,
            include,
            seed=args.seed,
            gamma=args.gamma,
            learner=learner,
            device=args.device,
        )
        for spec in specs
        for size in sizes
        for kind in labels
        for include in arms
    ]
    resolved = {"n_mdps": len(specs), "sizes": list(sizes), "labels": list(labels), "n_steps": n_steps}
    return specs, cells, default_out(args, experiment), run_config(experiment, args, resolved, specs)


def check_common(sizes: Sequence[int], labels: Sequence[str], gamma: float) -> tuple[int, ...]:
    """Validate sizes / label kinds / γ; return the sorted unique sizes."""
    if not sizes or any(int(n) < 1 for n in sizes):
        raise ValueError(f"--sizes: expected positive numbers of pairs, got {list(sizes)}")
    if not labels:
        raise ValueError("--labels: expected at least one of noiseless, stochastic")
    bad = [k for k in labels if k not in LABEL_KINDS]
    if bad:
        raise ValueError(f"--labels: expected noiseless or stochastic, got {bad[0]!r}")
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"--gamma: expected a discount in (0, 1), got {gamma}")
    return tuple(sorted({int(n) for n in sizes}))


def learner_settings(n_steps: int | None, learning_rate: float | None) -> dict[str, Any]:
    """The Â* learner's hyper-parameters with its current defaults filled in (JSON-able).

    Cells carry these resolved values, so a later change of :class:`~rlhf.learners.AdvantageLearner`'s
    defaults gives new cell keys instead of silently mixing results of two learners in one run folder.
    """
    import inspect

    from rlhf.learners import AdvantageLearner, PreferenceLearner

    params = inspect.signature(PreferenceLearner.__init__).parameters
    defaults = AdvantageLearner.training_defaults()
    lr = defaults.learning_rate if learning_rate is None else float(learning_rate)
    return {
        "learning_rate": float(lr),
        "n_steps": int(defaults.n_steps if n_steps is None else n_steps),
        "init_std": float(inspect.signature(AdvantageLearner.__init__).parameters["init_std"].default),
        "optimizer": str(params["optimizer"].default),
        "select_best": bool(params["select_best"].default),
    }


def learn_advantage_table(cell: Mapping[str, Any]) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Draw ``cell["size"]`` regret-labelled pairs on the cell's MDP and learn Â* from them.

    ``cell`` is an :func:`advantage_cell`. The dataset seed depends on (MDP, size, labels, seed) only
    and the learner's initialisation on (MDP, size, labels, seed) too, so the with/without-absorbing
    arms of one MDP and size share both; they differ only in whether segments with transitions from
    the absorbing state are resampled.

    Returns:
        ``(table (S, A), info)`` with JSON-able facts of the fit.
    """
    from rlhf.labelers import make_synthetic_dataset
    from rlhf.learners import AdvantageLearner

    spec, size, labels, seed = cell["mdp"], int(cell["size"]), str(cell["labels"]), int(cell["seed"])
    learner = cell["learner"]
    mdp = build_mdp(spec)
    rng = np.random.default_rng(cell_dataset_seed(spec, size, labels, seed))
    t0 = time.perf_counter()
    dataset = make_synthetic_dataset(
        mdp,
        size,
        rng,
        label_model="regret",
        noise=labels,  # type: ignore[arg-type]
        exclude_absorbing=not bool(cell["include_absorbing"]),
        gamma=float(cell["gamma"]),
    )
    t1 = time.perf_counter()
    model = AdvantageLearner(
        mdp,
        seed=stable_seed("advantage-learner", dict(spec), size, labels, seed) % (2**31),
        n_steps=learner["n_steps"],
        learning_rate=learner["learning_rate"],
        device=str(cell.get("device", "auto")),
        init_std=float(learner["init_std"]),
    )
    model.learn(dataset)
    t2 = time.perf_counter()
    term = np.asarray(mdp.terminal_mask, dtype=bool)
    absorbing = dataset.first.has_absorbing(term) | dataset.second.has_absorbing(term)
    info: dict[str, Any] = {
        "dataset_seconds": t1 - t0,
        "train_seconds": t2 - t1,
        "fraction_pairs_with_absorbing": float(absorbing.mean()) if absorbing.size else 0.0,
    }
    for name in ("final_loss", "best_loss"):
        value = getattr(model, name, None)
        if isinstance(value, (int, float, np.floating)):
            info[name] = float(value)
    return np.asarray(model.advantage_table, dtype=np.float64), info


def run_advantage_cell(cell: Mapping[str, Any]) -> dict[str, Any]:
    """Learn Â* for one (MDP, size, labels, with/without absorbing) cell and score its three uses.

    Result keys: the scaled return of each use in :data:`ADVANTAGE_USES`, ``max_advantage`` (the list
    of ``max_a Â*(s, a)`` over the start states, Figs. 8–9), its mean / mean |·| / median, and the
    fit facts of :func:`learn_advantage_table`.
    """
    spec = cell["mdp"]
    table, info = learn_advantage_table(cell)
    mdp = build_mdp(spec)
    evaluator = evaluator_for(spec, float(cell["gamma"]))
    t0 = time.perf_counter()
    scores = score_advantage(evaluator, table)
    maxes = max_advantage(table, np.asarray(mdp.initial_state_dist) > 0)
    result: dict[str, Any] = {k: scores[k] for k in ADVANTAGE_USES}
    result.update(
        {
            "max_advantage": np.round(maxes, 6).tolist(),
            "max_advantage_mean": float(maxes.mean()),
            "max_advantage_mean_abs": float(np.abs(maxes).mean()),
            "max_advantage_median": float(np.median(maxes)),
            "n_states": int(mdp.n_states),
            "shape": list(mdp.shape),
            "eval_seconds": time.perf_counter() - t0,
        }
    )
    result.update(info)
    return result


def advantage_cell(
    spec: Mapping[str, Any],
    size: int,
    labels: str,
    include_absorbing: bool,
    *,
    seed: int,
    gamma: float,
    learner: Mapping[str, Any],
    device: str,
) -> dict[str, Any]:
    """The JSON-able cell :func:`run_advantage_cell` runs (``learner``: a :func:`learner_settings` dict)."""
    return {
        "experiment": "advantage",
        "version": ADVANTAGE_CELL_VERSION,
        "mdp": dict(spec),
        "size": int(size),
        "labels": labels,
        "include_absorbing": bool(include_absorbing),
        "seed": int(seed),
        "gamma": float(gamma),
        "learner": dict(learner),
        "device": device,
    }


def advantage_compute_seconds(results: Sequence[Mapping[str, Any]]) -> float:
    """Summed compute time of advantage cells (dataset draw + training + evaluation)."""
    return float(sum(r["dataset_seconds"] + r["train_seconds"] + r["eval_seconds"] for r in results))


def run_and_report(
    args: RunFlags,
    *,
    experiment: str,
    resolved: tuple[list[dict[str, Any]], list[dict[str, Any]], Path, dict[str, Any]],
    cell_fn: Callable[[Mapping[str, Any]], dict[str, Any]],
    summarize: Callable[[list[dict[str, Any]], list[dict[str, Any]]], dict[str, Any]],
    compute_seconds: Callable[[list[dict[str, Any]]], float],
    plots: Callable[[Path, list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]], None],
    summary_text: Callable[[dict[str, Any], int, float], str],
    figures: Sequence[str],
) -> int:
    """Run (or resume) the cells and write config.json, results.json, the figures and summary.txt.

    Args:
        resolved: ``(specs, cells, out, config)`` of the command's flags.
        summarize: ``(cells, results) -> dict``, the body of results.json.
        plots: writes ``figures`` (file names in ``out``).

    Returns:
        0 (the exit code).
    """
    specs, cells, out, config = resolved
    with run_folder(out, experiment) as folder:
        folder.write_config(config)
        return _run_and_report(
            args,
            experiment,
            specs,
            cells,
            out,
            cell_fn,
            summarize,
            compute_seconds,
            plots,
            summary_text,
            figures,
        )


def _run_and_report(
    args: RunFlags,
    experiment: str,
    specs: list[dict[str, Any]],
    cells: list[dict[str, Any]],
    out: Path,
    cell_fn: Callable[[Mapping[str, Any]], dict[str, Any]],
    summarize: Callable[[list[dict[str, Any]], list[dict[str, Any]]], dict[str, Any]],
    compute_seconds: Callable[[list[dict[str, Any]]], float],
    plots: Callable[[Path, list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]], None],
    summary_text: Callable[[dict[str, Any], int, float], str],
    figures: Sequence[str],
) -> int:
    t0 = time.perf_counter()
    results = run_cells(
        cells,
        cell_fn,
        out,
        backend=args.backend,
        n_workers=args.workers,
        progress=args.progress,
        desc=experiment,
    )
    seconds = time.perf_counter() - t0
    summary = summarize(cells, results)
    write_json(
        out / "results.json",
        {
            "experiment": experiment,
            "n_mdps": len(specs),
            "wall_seconds": seconds,
            "cell_compute_seconds": compute_seconds(results),
            **summary,
        },
    )
    plots(out, cells, results, summary)
    text = summary_text(summary, len(specs), seconds)
    write_text(out / "summary.txt", text)
    print(text, end="")
    print("wrote " + ", ".join(str(out / name) for name in ("results.json", *figures)))
    return 0


def write_text(path: Path, text: str) -> None:
    from rlhf.io import atomic_open

    with atomic_open(path, "w") as f:
        f.write(text)


def fmt_p(p: float) -> str:
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"
