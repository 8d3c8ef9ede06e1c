#!/usr/bin/env python
"""The Â* learner's full-batch step through the pairs' distinct segments vs the generic tabular step.

    python benchmarks/advantage_step.py                         # 300 … 100 000 pairs, 3 rounds
    python benchmarks/advantage_step.py --sizes 100000 --rounds 5

One generated delivery board (``--board-seed``, default 0), noiseless regret labels with absorbing
transitions, 1000 Adam steps at lr 2 (the Â* defaults). ``segment`` is
:class:`rlhf.learners.AdvantageLearner` (its :class:`~rlhf.learners.advantage.SegmentTableVJP` step
when segments repeat); ``generic`` is the same table fitted by
``PartialReturnLearner(features="tabular")`` with the same settings (the generic sparse signed-count
step). The two alternate within each round; the table prints the process CPU time of ``learn()``
(the better estimate of unloaded wall time on a shared machine; one torch thread), the wall time,
the number of distinct segments and the largest relative difference of the two loss trajectories.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from delivery_env.generator import generate_random_board
from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import AdvantageLearner, PartialReturnLearner
from rlhf.models import PairBatch
from rlhf.models.tabular import segment_index
from rlhf.types import as_tabular_mdp


def _fit(learner, dataset) -> tuple[float, float, np.ndarray]:
    losses: list[float] = []
    c0, w0 = time.process_time(), time.perf_counter()
    learner.learn(dataset, callback=lambda loc, _g: losses.append(loc["loss_value"]) or True)
    return time.process_time() - c0, time.perf_counter() - w0, np.array(losses)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--sizes", type=int, nargs="+", default=[300, 3000, 10000, 30000, 100000])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--board-seed", type=int, default=0)
    args = parser.parse_args(argv)
    mdp = generate_random_board(args.board_seed).compile()
    arrays = as_tabular_mdp(mdp)
    print(
        f"board seed {args.board_seed}: S = {arrays.n_states}, A = {arrays.n_actions}; load {os.getloadavg()}"
    )
    print(
        "| pairs | distinct segments | segment CPU s | generic CPU s | generic / segment | wall s (seg / gen) | max rel. loss diff |"
    )
    print("|---|---|---|---|---|---|---|")
    for n in args.sizes:
        ds = make_synthetic_dataset(mdp, n, np.random.default_rng(0), label_model="regret", noise="noiseless")
        pairs = PairBatch.from_dataset(ds, arrays)
        trainable = AdvantageLearner(mdp).model.score.mask.reshape(-1)
        n_seg = segment_index(pairs, arrays.n_actions, trainable).n_segments
        seg_cpu, gen_cpu, seg_wall, gen_wall, diff = [], [], [], [], 0.0
        for _ in range(args.rounds):
            c, w, ls = _fit(AdvantageLearner(mdp, learning_rate=2.0, seed=0, device="cpu"), ds)
            seg_cpu.append(c), seg_wall.append(w)
            generic = PartialReturnLearner(mdp, features="tabular", learning_rate=2.0, seed=0, device="cpu")
            c, w, lg = _fit(generic, ds)
            gen_cpu.append(c), gen_wall.append(w)
            diff = max(diff, float(np.max(np.abs(ls - lg) / np.abs(lg))))
        s, g = float(np.median(seg_cpu)), float(np.median(gen_cpu))
        print(
            f"| {n} | {n_seg} | {s:.2f} | {g:.2f} | {g / s:.2f} | {np.median(seg_wall):.2f} / "
            f"{np.median(gen_wall):.2f} | {diff:.1e} |",
            flush=True,
        )
    print(f"load at the end {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
