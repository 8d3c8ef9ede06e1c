"""Online-loop targets (issue 11), measured, not asserted.

1. Delivery task: queries needed for scaled return ≥ 0.9 with regret-generated (noiseless) labels, per
   selector and model, over several seeds (the first round whose greedy/planned policy reaches 0.9;
   "never" if none within the budget).
2. The loop's own overhead per round (selection + learner update) against the agent's time per round:
   planning on the delivery task; an SB3 agent (PPO or DQN trained each round on the learned reward)
   with ``--env CartPole-v1`` (or any non-tabular env; ``--oracle`` the regret teacher's oracle folder).

Usage (writes ``OUT/benchmark.md`` and everything ``train.py online`` writes):

    python benchmarks/online.py --out runs/bench-online --queries 100 --seeds 5 --n-rounds 5 \\
        --n-members 3 --methods uniform_regret disagreement_regret regret_aware_regret \\
        uniform_partial_return disagreement_partial_return
    python benchmarks/online.py --env CartPole-v1 --oracle /work/peers-out/oracles/CartPole-v1 \\
        --out runs/bench-online-cartpole --queries 200 --seeds 1 --methods uniform_regret regret_aware_regret
    python benchmarks/online.py --from-run runs/bench-online-cartpole     # the table of a finished run

Reruns resume (finished loops are reused). Times are per round, mean over rounds and seeds: wall
seconds (``time.perf_counter``) and, where the run recorded them, CPU seconds of the process
(``time.process_time``); ``overhead / agent`` = (select + update) / agent, in CPU time where known.
Write the command and ``uptime`` beside the numbers.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import delivery_env  # noqa: F401  (registers the ids)
from rlhf.experiments.online import OnlineSettings, queries_to_reach, run_online
from rlhf.experiments.online_env import EnvOnlineSettings, is_tabular_env, run_env_online
from rlhf.io import read_json


def _row(method: str, runs: list[dict[str, Any]], threshold: float) -> str:
    reach = [queries_to_reach(r["curve"], threshold) for r in runs]
    final = np.array([r["curve"][-1][1] for r in runs])
    rounds = [x for r in runs for x in r["rounds"] if not x.get("replayed")] or [
        x for r in runs for x in r["rounds"]
    ]
    wall = {
        k: float(np.mean([x[f"{k}_seconds"] for x in rounds]))
        for k in ("collect", "select", "update", "agent")
    }
    cpu = {
        k: float(np.mean([x.get(f"{k}_cpu_seconds", np.nan) for x in rounds]))
        for k in ("select", "update", "agent")
    }
    use = cpu if np.isfinite(list(cpu.values())).all() and cpu["agent"] > 0 else wall
    trained = use["agent"] > 1e-3  # greedy Â* and planning agents train nothing
    ratio = f"{(use['select'] + use['update']) / use['agent']:.3f}" if trained else "— (no training)"
    cpu_cells = " / ".join(f"{cpu[k]:.3f}" for k in ("select", "update", "agent"))
    return (
        f"| {method} | {', '.join('never' if q is None else str(q) for q in reach)} "
        f"| {sum(q is not None for q in reach)}/{len(reach)} | {final.mean():.3f} ± {final.std():.3f} "
        f"| {wall['collect']:.3f} | {wall['select']:.3f} | {wall['update']:.2f} | {wall['agent']:.2f} "
        f"| {cpu_cells} | {ratio} |"
    )


def table(out: Path, command: str) -> str:
    curves = read_json(out / "curves.json")
    results = read_json(out / "results.json")
    threshold = float(results.get("threshold_90", 0.9))
    lines = [
        f"`{command}`  ",
        f"load: `{subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}`, "
        f"{os.cpu_count()} CPUs; threshold {threshold:.4g}",
        "",
        "| method | queries to threshold, per seed | reached | final return (mean ± std) "
        "| collect s/round | select s/round | update s/round | agent s/round "
        "| CPU s/round select / update / agent | overhead / agent |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [_row(method, block["runs"], threshold) for method, block in curves.items()]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path)
    p.add_argument("--from-run", type=Path, help="only print the table of a finished run folder")
    p.add_argument("--env", default="delivery_env/Delivery-v0")
    p.add_argument("--oracle", default=None, help="non-tabular env: the regret teacher's oracle folder")
    p.add_argument("--queries", type=int, default=100)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--n-rounds", type=int, default=None)
    p.add_argument("--n-members", type=int, default=3)
    p.add_argument("--regret-steps", type=int, default=100)
    p.add_argument("--agent", choices=["ppo", "dqn"], default="ppo")
    p.add_argument("--agent-steps", type=int, default=3000)
    p.add_argument("--active-first-round", action="store_true")
    p.add_argument(
        "--methods", nargs="+", default=["uniform_regret", "disagreement_regret", "regret_aware_regret"]
    )
    a = p.parse_args()
    command = " ".join(sys.argv)
    if a.from_run is not None:
        print(table(a.from_run, command), end="")
        return 0
    if a.out is None:
        p.error("--out is required (or --from-run)")
    if is_tabular_env(a.env):
        settings = OnlineSettings(
            env_id=a.env, queries=a.queries, seeds=tuple(range(a.seeds)), methods=tuple(a.methods),
            n_rounds=a.n_rounds or 5, n_members=a.n_members,
            steps_per_round={"partial_return": 300, "regret": a.regret_steps, "greedy_advantage": 300},
            active_first_round=a.active_first_round,
        )  # fmt: skip
        run_online(settings, a.out, command="benchmark-online", progress=print)
    else:
        env_settings = EnvOnlineSettings(
            env_id=a.env, queries=a.queries, seeds=tuple(range(a.seeds)), methods=tuple(a.methods),
            oracle_dir=a.oracle, n_rounds=a.n_rounds or 6, n_members=a.n_members, agent=a.agent,
            agent_steps=a.agent_steps,
        )  # fmt: skip
        run_env_online(env_settings, a.out, command="benchmark-online", progress=print)
    text = table(a.out, command)
    (a.out / "benchmark.md").write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
