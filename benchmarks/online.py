"""Online-loop targets on the delivery task (issue 11), measured, not asserted.

1. Queries needed for scaled return ≥ 0.9 with regret-generated (noiseless) labels, per selector and
   model, over several seeds (the first round whose greedy/planned policy reaches 0.9; "never" if
   none within the budget).
2. The loop's own overhead per round (selection + learner update) against the agent's time per round
   (planning here; an SB3 agent's training where ``--agent-steps`` is given to a custom loop).

Usage (writes ``OUT/benchmark.md`` and everything ``train.py online`` writes):

    python benchmarks/online.py --out runs/bench-online --queries 100 --seeds 5 --n-rounds 5 \\
        --n-members 3 --methods uniform_regret disagreement_regret regret_aware_regret \\
        uniform_partial_return disagreement_partial_return

Reruns resume (finished loops are reused). Write the command and ``uptime`` beside the numbers.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import delivery_env  # noqa: F401  (registers the ids)
from rlhf.experiments.online import OnlineSettings, queries_to_reach, run_online
from rlhf.io import read_json


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--queries", type=int, default=100)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--n-rounds", type=int, default=5)
    p.add_argument("--n-members", type=int, default=3)
    p.add_argument("--regret-steps", type=int, default=100)
    p.add_argument("--active-first-round", action="store_true")
    p.add_argument(
        "--methods", nargs="+", default=["uniform_regret", "disagreement_regret", "regret_aware_regret"]
    )
    a = p.parse_args()
    settings = OnlineSettings(
        env_id="delivery_env/Delivery-v0",
        queries=a.queries,
        seeds=tuple(range(a.seeds)),
        methods=tuple(a.methods),
        n_rounds=a.n_rounds,
        n_members=a.n_members,
        steps_per_round={"partial_return": 300, "regret": a.regret_steps, "greedy_advantage": 300},
        active_first_round=a.active_first_round,
    )
    run_online(settings, a.out, command="benchmark-online", progress=print)
    curves = read_json(a.out / "curves.json")
    lines = [
        f"`{' '.join(sys.argv)}`  ",
        f"load: `{subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}`, "
        f"{os.cpu_count()} CPUs",
        "",
        "| method | queries to ≥ 0.9, per seed | reached | final scaled return (mean ± std) "
        "| select s/round | update s/round | agent s/round |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, block in curves.items():
        runs = block["runs"]
        reach = [queries_to_reach(r["curve"]) for r in runs]
        final = np.array([r["curve"][-1][1] for r in runs])
        rounds = [x for r in runs for x in r["rounds"]]
        per = {k: np.mean([x[f"{k}_seconds"] for x in rounds]) for k in ("select", "update", "agent")}
        lines.append(
            f"| {method} | {', '.join('never' if q is None else str(q) for q in reach)} "
            f"| {sum(q is not None for q in reach)}/{len(reach)} | {final.mean():.3f} ± {final.std():.3f} "
            f"| {per['select']:.3f} | {per['update']:.2f} | {per['agent']:.3f} |"
        )
    text = "\n".join(lines) + "\n"
    (a.out / "benchmark.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
