"""The process backend's warm workers: cells of one MDP go to one worker in a row (so its per-process
caches serve them), and the largest group is shared once none is left unstarted."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from rlhf.experiments.backends import _AffinityQueue, affinity_group
from rlhf.experiments.runner import run_cells

sys.path.insert(0, str(Path(__file__).parent))
import warm_cells  # a module of cell functions the workers import


def _cells(groups: str, n: int) -> list[tuple[str, dict]]:
    """``n`` cells per group, interleaved: a0 b0 a1 b1 …"""
    return [(f"{g}{i}", {"mdp": {"name": g}, "i": i}) for i in range(n) for g in groups]


def test_the_queue_hands_out_whole_groups_then_shares_the_largest() -> None:
    q = _AffinityQueue(_cells("ab", 3))
    g0, (k, _) = q.take(None)  # type: ignore[misc]
    assert k == "a0"
    assert [q.take(g0)[1][0] for _ in range(2)] == ["a1", "a2"]  # type: ignore[index]
    g1, (k, _) = q.take(g0)  # type: ignore[misc]  # group a is done: the next unstarted group
    assert k == "b0" and g1 != g0
    assert q.take(None)[1][0] == "b2"  # type: ignore[index]  # nothing unstarted: the end of the largest
    assert q.take(g1)[1][0] == "b1"  # type: ignore[index]
    assert q.take(g1) is None and q.take(None) is None


def test_groups_are_the_mdp_specs() -> None:
    assert affinity_group({"mdp": {"seed": 1, "name": "x"}}) == affinity_group(
        {"mdp": {"name": "x", "seed": 1}}
    )
    assert affinity_group({"mdp": {"seed": 1}}) != affinity_group({"mdp": {"seed": 2}})
    assert affinity_group({"x": 1}) == ""


def test_one_worker_runs_each_mdps_cells_in_a_row(tmp_path) -> None:
    cells = [c for _, c in _cells("abc", 3)]  # given interleaved
    t0 = time.time()
    results = run_cells(
        cells, warm_cells.cell, tmp_path / "run", backend="process", n_workers=1, progress=False
    )
    assert [r["i"] for r in results] == [c["i"] for c in cells]
    order = [r["name"] for r in sorted(results, key=lambda r: r["started"])]
    assert order == ["a"] * 3 + ["b"] * 3 + ["c"] * 3
    assert len({r["pid"] for r in results}) == 1 and results[0]["pid"] != os.getpid()
    assert all(t0 <= r["imported"] < min(x["started"] for x in results) for r in results)  # one import
    # and its cache saw each MDP once
    first = {r["name"]: r["cache_hit"] for r in sorted(results, key=lambda r: r["started"])[::3]}
    assert first == {"a": False, "b": False, "c": False}
    assert sum(r["cache_hit"] for r in results) == 6
