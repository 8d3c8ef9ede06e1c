"""Flags → settings → run → report, shared by the Â* commands (``absorbing``, ``advantage-vs-reward``,
``shaping``). The science is in :mod:`rlhf.experiments.advantage_cells` and its siblings."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rlhf.experiments.advantage_cells import (
    AdvantageLearnerSettings,
    AdvantageSettings,
    advantage_cells,
)
from rlhf.experiments.protocol_cells import run_advantage_cell_any, with_protocol
from rlhf.experiments.runner import run_folder
from rlhf.io import write_json
from rlhf_commands._flags import (
    MdpFlags,
    RunFlags,
    default_out,
    flag_errors,
    mdp_specs,
    pick,
    run_config,
    run_experiment_cells,
    write_text,
)
from rlhf_commands._mdps import DELIVERY

LABEL_KINDS: tuple[str, ...] = ("noiseless", "stochastic")
DEFAULT_SIZES: tuple[int, ...] = (300, 1000, 3000, 10000, 30000, 100000)
DEFAULT_N_MDPS = 90

USE_LABELS: dict[str, str] = {
    "greedy_advantage": "greedy Â*",
    "advantage_as_reward": "greedy Q*_{r=Â*}",
    "shifted_advantage_as_reward": "greedy Q*_{r=shifted Â*}",
}

ADVANTAGE_CELL = functools.partial(run_advantage_cell_any, domain=DELIVERY)
"""The advantage cell function on the delivery domain (picklable, for the runner's workers)."""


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
    """Adam step size of the Â* learner (default: AdvantageLearner's for a table, currently 2.0; 0.05 before the validation of docs/reproduction_advantage.md)."""
    device: str = "auto"
    """Torch device of the learner: auto (CUDA if available), cpu or cuda."""
    protocol: Literal["project", "authors", "authors-released"] = "project"
    """project: ours; authors: the authors' (rlhf.experiments.protocols.AUTHORS: the without arm drops
    and resamples every pair with a terminal s_t or s_{t+1}, Adam lr 2 × 1000 steps, last iterate,
    seeded U(±1/√(S·A)) init, labels rounded to 2 dp, exact-tie greedy policies, near-optimal ≥ 0.9;
    --learning-rate is then unused, --n-steps still applies); authors-released: the authors' plus the
    released code's zeroed terminal-entering features and labels from V′ without the terminal reward
    (reproduces Fig. 8 and the Â*-as-reward null result only)."""


@dataclass
class AdvantageArgs(RunFlags, DatasetFlags, MdpFlags):
    """The flags shared by ``absorbing`` and ``advantage-vs-reward``."""


Resolved = tuple[list[dict[str, Any]], list[dict[str, Any]], Path, dict[str, Any]]
"""``(specs, cells, out, config)`` of a command's flags."""


def resolve_advantage_run(
    args: AdvantageArgs,
    experiment: str,
    arms: Sequence[bool],
    *,
    quick_n_mdps: int,
    quick_sizes: tuple[int, ...],
    quick_n_steps: int,
) -> Resolved:
    """Validate the flags and list the advantage cells: every (MDP, size, labels, include_absorbing in arms).

    ``--quick`` uses ``quick_n_mdps`` MDPs, ``quick_sizes``, noiseless labels and ``quick_n_steps``
    learner steps, each unless the flag is given explicitly.
    """
    sizes = pick(args.sizes, args.quick, default=DEFAULT_SIZES, quick_default=quick_sizes)
    labels = pick(args.labels, args.quick, default=("noiseless", "stochastic"), quick_default=("noiseless",))
    n_steps = pick(args.n_steps, args.quick, default=None, quick_default=quick_n_steps)
    with flag_errors(args):
        settings = AdvantageSettings(
            sizes=tuple(sizes),
            labels=tuple(labels),
            learner=AdvantageLearnerSettings.resolve(n_steps, args.learning_rate),
            gamma=args.gamma,
            seed=args.seed,
            device=args.device,
        )
    specs = mdp_specs(args, args.quick, default_n_mdps=DEFAULT_N_MDPS, quick_n_mdps=quick_n_mdps)
    cells = [with_protocol(c, args.protocol, n_steps=n_steps) for c in advantage_cells(settings, specs, arms)]
    resolved = {
        "n_mdps": len(specs),
        "sizes": list(settings.sizes),
        "labels": list(settings.labels),
        "n_steps": n_steps,
        "protocol": args.protocol,
    }
    return specs, cells, default_out(args, experiment), run_config(experiment, args, resolved, specs)


def run_and_report(
    args: RunFlags,
    *,
    experiment: str,
    resolved: Resolved,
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
        t0 = time.perf_counter()
        results = run_experiment_cells(args, cells, cell_fn, out, experiment)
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
