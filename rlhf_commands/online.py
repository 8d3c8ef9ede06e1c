"""``python train.py online``: the online preference loop, query selectors × preference models, several
seeds, curves of true (scaled) return against queries used (issue 11; :mod:`rlhf.experiments.online`).

Outputs in ``--out``: ``config.json``, ``results.json`` (``{"env", "queries", "methods": {name:
{"true_return", "true_return_std", "curve"}}}``, true return = exact scaled return), ``curves.json``
(per seed, with per-round timings), ``curves.png``, and ``loops/<method>/seed_<s>/`` (labels,
``progress.csv``, TensorBoard events). A rerun with the same flags resumes without asking the teacher
again for labelled pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import delivery_env  # noqa: F401  (registers the delivery_env/* ids)
from rlhf.experiments.online import DEFAULT_METHODS, OnlineSettings, run_online
from rlhf_commands._flags import pick

QUICK_METHODS: tuple[str, ...] = ("uniform_partial_return", "regret_aware_regret", "greedy_advantage_uniform")


@dataclass
class Args:
    """The online loop: selectors (uniform, disagreement, regret-aware) × models (partial return, regret,
    greedy Â*), true scaled return against queries used."""

    env: str = "delivery_env/Delivery-v0"
    """A tabular Gymnasium env id with exact evaluation (the delivery task by default)."""
    queries: int | None = None
    """Total queries asked of the teacher per loop (default 200; 24 with --quick)."""
    out: Path | None = None
    """Run folder (default runs/online, or runs/online-quick with --quick). Reruns resume."""
    seed: int = 0
    """First seed."""
    seeds: int | None = None
    """Number of seeds, seed … seed + seeds − 1 (default 5; 1 with --quick)."""
    methods: tuple[str, ...] | None = None
    """Methods <selector>_<model> or greedy_advantage_<selector> (default: all seven; three with --quick)."""
    teacher: Literal["regret", "partial_return"] = "regret"
    """The synthetic teacher (noiseless)."""
    n_rounds: int | None = None
    """Rounds of the query schedule (default 8; 3 with --quick)."""
    n_members: int | None = None
    """Ensemble members (default 4; 2 with --quick)."""
    verbose: bool = False
    """Print every round."""
    quick: bool = False
    """A small version for tests and CI."""


def run(args: Args) -> int:
    quick = args.quick
    settings = OnlineSettings(
        env_id=args.env,
        queries=pick(args.queries, quick, default=200, quick_default=24),
        seeds=tuple(range(args.seed, args.seed + pick(args.seeds, quick, default=5, quick_default=1))),
        methods=tuple(args.methods) if args.methods else (QUICK_METHODS if quick else DEFAULT_METHODS),
        teacher=args.teacher,
        n_rounds=pick(args.n_rounds, quick, default=8, quick_default=3),
        n_members=pick(args.n_members, quick, default=4, quick_default=2),
        **({"first_round_steps": 200} if quick else {}),
    )
    out = args.out or Path("runs/online-quick" if quick else "runs/online")
    results = run_online(settings, out, verbose=int(args.verbose), progress=print)
    width = max(len(m) for m in results["methods"])
    for name, row in results["methods"].items():
        print(f"{name:<{width}}  scaled return {row['true_return']:.3f} ± {row['true_return_std']:.3f}")
    print(f"wrote {out / 'results.json'} and {out / 'curves.png'}")
    return 0
