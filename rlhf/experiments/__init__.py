"""The experiments: resumable, parallel sweeps over JSON-able cells, their science and statistics.

* :func:`run_cells` (:mod:`~rlhf.experiments.runner`) runs a top-level function over a list of cells
  (serially, in a local process pool, or as Ray tasks), storing every finished cell atomically so a
  rerun after a kill continues where it stopped; run folders, locks and interruptions are in
  :mod:`~rlhf.experiments.run_folders`, keys and records in :mod:`~rlhf.experiments.cells`;
* the science of each experiment is a module of functions of a *domain*
  (:mod:`~rlhf.experiments.domain`: a JSON-able spec → MDP / env), cells and frozen settings, returning
  records: :mod:`~rlhf.experiments.sweep` (Fig. 7), :mod:`~rlhf.experiments.human_partitions`
  (Figs. 6, 12), :mod:`~rlhf.experiments.absorbing` (Figs. 8–9),
  :mod:`~rlhf.experiments.advantage_vs_reward` (§7.3), :mod:`~rlhf.experiments.shaping` (Fig. 10),
  sharing :mod:`~rlhf.experiments.reward_learning` and :mod:`~rlhf.experiments.advantage_cells`;
* :mod:`rlhf.experiments.stats` holds the paired Wilcoxon test, the near-optimal fraction and the
  clipped mean used to summarise scaled returns (SPEC §5).
"""

from __future__ import annotations

from rlhf.experiments.runner import cell_key, load_finished_cells, run_cells
from rlhf.experiments.stats import (
    NEAR_OPTIMAL_THRESHOLD,
    WilcoxonResult,
    clipped_mean,
    fraction_near_optimal,
    summarize_scaled_returns,
    wilcoxon_paired,
)

__all__ = [
    "NEAR_OPTIMAL_THRESHOLD",
    "WilcoxonResult",
    "cell_key",
    "clipped_mean",
    "fraction_near_optimal",
    "load_finished_cells",
    "run_cells",
    "summarize_scaled_returns",
    "wilcoxon_paired",
]
