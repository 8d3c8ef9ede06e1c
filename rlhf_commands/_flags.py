"""The flags every experiment command shares, and the steps from flags to a run.

* :class:`RunFlags` — discount, run folder and execution: ONE dataclass every experiment command's
  ``Args`` inherits (``sweep``, ``human``, ``absorbing``, ``advantage-vs-reward``, ``shaping``);
* :class:`MdpFlags` — which MDPs (generated boards or a folder of MDP files);
* :func:`pick` — ``--quick`` defaults that never override an explicit flag;
* :func:`flag_errors` — a settings dataclass's ``ValueError("sizes: …")`` becomes ``--sizes: …``;
* :func:`run_experiment_cells` — :func:`rlhf.experiments.runner.run_cells` with the run flags.

A command's ``Args`` lists MDP flags first, then its own, then the run flags (dataclass fields follow
the reverse MRO, so ``class Args(RunFlags, Own, MdpFlags)``). A command redefines a field (same
default) where its help text differs; the field keeps its place.
"""

from __future__ import annotations

import contextlib
import dataclasses
import subprocess
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from rlhf.experiments.runner import run_cells
from rlhf_commands._mdps import folder_specs, generator_specs

T = TypeVar("T")


def pick(value: T | None, quick: bool, *, default: T, quick_default: T) -> T:
    """The value of a flag whose default depends on ``--quick``: the flag if the user gave it (not
    ``None``), else ``quick_default`` with ``--quick`` and ``default`` without."""
    if value is not None:
        return value
    return quick_default if quick else default


@dataclass
class MdpFlags:
    """Which MDPs an experiment runs on."""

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
class RunFlags:
    """Discount, run folder and execution of an experiment (shared by every experiment command)."""

    gamma: float = 0.999
    """Discount of the labels' A* and of the evaluation (the reference uses 0.999)."""
    out: Path | None = None
    """Run folder (default runs/<command>, or runs/<command>-quick with --quick). Reruns resume."""
    backend: Literal["process", "serial", "ray"] = "process"
    """Where cells run: a local process pool, this process, or Ray (pip install 'regret-rlhf[ray]')."""
    workers: int | None = None
    """Parallel workers (default: all CPUs)."""
    quick: bool = False
    """A small version for tests and CI (flags given explicitly win)."""
    progress: bool = True
    """Show a progress bar."""


def mdp_specs(args: MdpFlags, quick: bool, *, default_n_mdps: int, quick_n_mdps: int) -> list[dict[str, Any]]:
    """Generated boards (seeds ``--seed …``) or the ``*.json`` MDPs of ``--mdps`` (first ``--mdp-limit``);
    with ``quick`` ``quick_n_mdps`` MDPs unless --n-mdps / --mdp-limit say otherwise."""
    n_mdps = pick(args.n_mdps, quick, default=default_n_mdps, quick_default=quick_n_mdps)
    if n_mdps < 1:
        raise ValueError(f"--n-mdps: expected at least 1, got {n_mdps}")
    if args.mdps is not None:
        return folder_specs(args.mdps, pick(args.mdp_limit, quick, default=None, quick_default=quick_n_mdps))
    return generator_specs(n_mdps, args.seed)


def default_out(args: RunFlags, experiment: str) -> Path:
    """--out, or ``runs/<experiment>`` (``runs/<experiment>-quick`` with --quick)."""
    return args.out or Path(f"runs/{experiment}-quick" if args.quick else f"runs/{experiment}")


def _flag(name: str, renames: Mapping[str, str]) -> str:
    return renames.get(name, "--" + name.replace("_", "-"))


@contextlib.contextmanager
def flag_errors(args: Any, renames: Mapping[str, str] | None = None) -> Iterator[None]:
    """Name the flag in a settings error: ``ValueError("sizes: …")`` → ``ValueError("--sizes: …")``.

    A message that starts with ``name:`` (or ``a / b:``) where each name is a field of ``args`` (or a
    key of ``renames``, mapped to its flag) is re-raised with the flag names; any other error as it is.
    """
    renames = dict(renames or {})
    known = {f.name for f in dataclasses.fields(args)} | set(renames)
    try:
        yield
    except ValueError as e:
        head, sep, rest = str(e).partition(":")
        names = head.split(" / ")
        if not sep or not all(n in known for n in names):
            raise
        raise ValueError(" / ".join(_flag(n, renames) for n in names) + sep + rest) from None


def run_config(
    experiment: str, args: Any, resolved: Mapping[str, Any], specs: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """config.json of a run: the flags as given, the values ``--quick`` resolved them to, the MDPs used."""
    return {
        "experiment": experiment,
        **{k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(args).items()},
        "resolved": dict(resolved),
        "mdps_used": [s["name"] for s in specs],
    }


def run_experiment_cells(
    args: RunFlags,
    cells: Sequence[Mapping[str, Any]],
    fn: Callable[[Mapping[str, Any]], dict[str, Any]],
    out: Path,
    desc: str,
) -> list[dict[str, Any]]:
    """:func:`~rlhf.experiments.runner.run_cells` with ``--backend``, ``--workers`` and ``--progress``."""
    return run_cells(
        cells, fn, out, backend=args.backend, n_workers=args.workers, progress=args.progress, desc=desc
    )


def code_version() -> dict[str, Any]:
    """The git commit of the checkout and whether the library folders have uncommitted changes."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "rlhf", "delivery_env", "rlhf_commands"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "uncommitted": None}
    return {"commit": head or None, "uncommitted": [d.strip() for d in dirty if d.strip()]}


def write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically."""
    from rlhf.io import atomic_open

    with atomic_open(path, "w") as f:
        f.write(text)


def fmt_p(p: float) -> str:
    """A p-value with 2 significant digits (scientific below 0.001)."""
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"
