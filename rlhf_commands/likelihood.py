"""``python train.py likelihood``: how well partial return and regret explain preference data (Tables 1–2).

For every condition found in ``--data`` — the published human format
(``<C>_full_filtered_{segment_pairs,Y}.npy``) and ``*.npz`` preference datasets
(:meth:`rlhf.datasets.PreferenceDataset.save`; condition = metadata ``"condition"``, else the file
stem) — prints and writes the k-fold cross-validated cross-entropy of the uninformed, partial-return
and regret models under the board's true reward (see :mod:`rlhf.likelihood`).
The run folder is checked first (another command's ``--out`` is refused, a live run's too); all
data are then read and checked before ``results.json`` is written.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from delivery_env import Board, compile_board, delivery_task
from delivery_env.human import load_human_condition
from delivery_env.mdp import DeliveryMDP
from rlhf.datasets import PreferenceDataset
from rlhf.experiments.runner import check_run_folder, run_folder
from rlhf.human import find_human_conditions, pairs_path, unpaired_human_files
from rlhf.io import read_json, write_json
from rlhf.labelers import SegmentStatistics
from rlhf.likelihood import likelihood_analysis
from rlhf_commands._mdps import HUMAN_DATA


@dataclass
class Args:
    """Held-out cross-entropy of the uninformed, partial-return and regret preference models (thesis
    Tables 1–2) on every condition in a folder."""

    data: Path = HUMAN_DATA
    """Folder with human-format files (<C>_full_filtered_segment_pairs.npy + <C>_full_filtered_Y.npy)
    and/or *.npz preference datasets (default: the published human data, ../shared/data/human)."""
    out: Path = Path("runs/likelihood")
    """Run folder; config.json and results.json are written there."""
    folds: int = 10
    """Number of cross-validation folds (β is refit on each training split)."""
    seed: int = 0
    """Seed of the fold permutation."""
    gamma: float = 1.0
    """Discount of V* and A* for the regret statistic (the human data's X files use 1.0)."""
    board: Path | None = None
    """Board file (JSON or text; a JSON "reward_weights" field is used if present). Default: the
    delivery task with its true reward."""


def _load_mdp(board_path: Path | None) -> tuple[DeliveryMDP, str]:
    if board_path is None:
        return compile_board(delivery_task()), "delivery_task"
    board = Board.load(board_path)
    weights = None
    if board_path.suffix == ".json":
        data = read_json(board_path)  # valid JSON: Board.load has read it; bounded all the same
        if isinstance(data, dict) and "reward_weights" in data:
            try:
                weights = np.asarray(data["reward_weights"], dtype=np.float64)
            except (ValueError, TypeError) as e:
                raise ValueError(f"{board_path}: reward_weights: expected 6 numbers ({e})") from None
    try:
        return compile_board(board, weights), board.name
    except ValueError as e:
        raise ValueError(f"{board_path}: {e}") from None


def _check_dynamics(dataset: PreferenceDataset, mdp: DeliveryMDP, where: Path) -> None:
    """Every recorded transition must be possible on the board (catches data from another board)."""
    try:
        dataset.check_mdp(mdp.n_states, mdp.n_actions)
    except ValueError as e:
        raise ValueError(f"{where}: {e} (board has {mdp.n_states} states)") from None
    p = mdp.transition_matrix
    for name, seg in (("first", dataset.first), ("second", dataset.second)):
        prob = p[seg.states[:, :-1], seg.actions, seg.states[:, 1:]]
        bad = np.argwhere(prob <= 0)
        if bad.size:
            i, t = (int(x) for x in bad[0])
            raise ValueError(
                f"{where}: pair {i}, {name} segment, step {t}: transition "
                f"{seg.states[i, t]} -{seg.actions[i, t]}-> {seg.states[i, t + 1]} is impossible on this board"
            )


def load_conditions(folder: Path, mdp: DeliveryMDP) -> dict[str, tuple[PreferenceDataset, str]]:
    """``condition -> (dataset, source file)`` for every dataset in ``folder``; ``ValueError`` on bad data."""
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a directory")
    orphans = unpaired_human_files(folder)
    if orphans:
        raise ValueError(f"{orphans[0]}: has no matching segment_pairs/Y partner file")
    out: dict[str, tuple[PreferenceDataset, str]] = {}
    for cond in find_human_conditions(folder):
        out[cond] = (load_human_condition(folder, cond, mdp), str(pairs_path(folder, cond)))
    for path in sorted(folder.glob("*.npz")):
        ds = PreferenceDataset.load(path)
        cond = ds.metadata.get("condition", path.stem)
        if not isinstance(cond, str) or not cond:
            raise ValueError(f"{path}: metadata 'condition' must be a non-empty string, got {cond!r}")
        if cond in out:
            raise ValueError(f"{path}: condition {cond!r} is also in {out[cond][1]}")
        _check_dynamics(ds, mdp, path)
        out[cond] = (ds, str(path))
    if not out:
        raise ValueError(
            f"{folder}: no preference data (expected <C>_full_filtered_segment_pairs.npy with "
            "<C>_full_filtered_Y.npy, or *.npz preference datasets)"
        )
    for cond, (ds, src) in out.items():
        if len(ds) == 0:
            raise ValueError(f"{src}: condition {cond!r} has no preference pairs")
    return out


def run(args: Args) -> int:
    if args.folds < 2:
        raise ValueError(f"--folds must be at least 2, got {args.folds}")
    if not (0.0 <= args.gamma <= 1.0):
        raise ValueError(f"--gamma must be in [0, 1], got {args.gamma}")
    # --out first (writing nothing), then every input, then the folder is claimed and the table computed.
    check_run_folder(Path(args.out), "likelihood")
    mdp, board_name = _load_mdp(args.board)
    conditions = load_conditions(Path(args.data), mdp)
    for cond, (ds, src) in conditions.items():
        if len(ds) < args.folds:
            raise ValueError(
                f"{src}: condition {cond!r} has {len(ds)} pairs, fewer than --folds {args.folds}"
            )
    stats = SegmentStatistics.from_mdp(mdp, gamma=args.gamma)
    if not stats.converged:
        raise ValueError(f"value iteration did not converge on board {board_name!r} at gamma={args.gamma}")
    with run_folder(Path(args.out), "likelihood") as folder:
        folder.write_config({key: (str(v) if isinstance(v, Path) else v) for key, v in asdict(args).items()})
        return _report(args, folder.path, mdp, board_name, conditions, stats)


def _report(
    args: Args,
    out_dir: Path,
    mdp: DeliveryMDP,
    board_name: str,
    conditions: dict[str, tuple[PreferenceDataset, str]],
    stats: SegmentStatistics,
) -> int:

    results: dict[str, Any] = {}
    for cond, (ds, src) in conditions.items():
        res = likelihood_analysis(ds, stats, np.random.default_rng(args.seed), folds=args.folds)
        results[cond] = {**res.to_json(), "source": src}

    header = f"{'condition':<22} {'n':>6} {'uninformed':>10} {'partial_return':>14} {'regret':>8} {'β_pr':>8} {'β_regret':>8}"
    print(
        f"held-out cross-entropy (nats), {args.folds}-fold CV, seed {args.seed}, γ = {args.gamma}, board {board_name}"
    )
    print(header)
    print("-" * len(header))
    for cond, r in results.items():
        print(
            f"{cond:<22} {r['n']:>6} {r['uninformed']:>10.3f} {r['partial_return']:>14.3f} {r['regret']:>8.3f} "
            f"{r['beta_partial_return']:>8.4f} {r['beta_regret']:>8.4f}"
        )
    out = {
        "conditions": results,
        "settings": {
            "data": str(args.data),
            "folds": args.folds,
            "seed": args.seed,
            "gamma": args.gamma,
            "board": board_name,
            "reward_weights": mdp.reward_weights.tolist(),
            "uninformed": math.log(2.0),
        },
    }
    write_json(out_dir / "results.json", out)
    print(f"wrote {out_dir / 'results.json'}")
    return 0
