"""``python train.py online``: the online preference loop, query selectors × preference models, several
seeds, curves of true return against queries used (issue 11). A tabular env (the delivery task) runs
:mod:`rlhf.experiments.online` (tabular learners, exact scaled return); any other env with discrete
actions (CartPole-v1, Acrobot-v1) runs :mod:`rlhf.experiments.online_env` (neural ensembles, an SB3
agent trained each round on the learned reward, true episode return).

Outputs in ``--out``: ``config.json``, ``results.json`` (``{"env", "queries", "methods": {name:
{"true_return", "true_return_std", "curve"}}}``, true return = exact scaled return), ``curves.json``
(per seed, with per-round timings), ``curves.png``, and ``loops/<method>/seed_<s>/`` (labels,
``progress.csv``, TensorBoard events). A rerun with the same flags resumes without asking the teacher
again for labelled pairs.

``--teacher human --queue DB``: people answer instead of a synthetic teacher. Each round's queries are
posted to the study database ``DB`` (:class:`elicitation.queue.StudyQueue`), which
``train.py elicit --db DB --queue`` serves to participants, and the loop waits for their answers
(:class:`rlhf.teachers.QueueTeacher`: until ``--proceed-at`` of them are answered, or ``--answer-timeout``
seconds have passed). Defaults then: one method (``regret_aware_regret``) and one seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import delivery_env  # noqa: F401  (registers the delivery_env/* ids)
from rlhf.experiments.online import DEFAULT_METHODS, OnlineSettings, run_online
from rlhf.experiments.online_env import ENV_DEFAULT_METHODS, EnvOnlineSettings, is_tabular_env, run_env_online
from rlhf_commands._flags import pick

if TYPE_CHECKING:
    from rlhf.teachers import QueueTeacher

QUICK_METHODS: tuple[str, ...] = ("uniform_partial_return", "regret_aware_regret", "greedy_advantage_uniform")
ENV_QUICK: dict[str, object] = {
    "queries": 24, "n_rounds": 3, "n_members": 2, "agent_steps": 512, "eval_episodes": 2,
    "first_round_epochs": 30, "epochs_per_round": 10, "oracle_timesteps": 2000,
}  # fmt: skip
"""``--quick`` on a non-tabular env: a DQN oracle of 2,000 steps (poor, but it labels), 3 short rounds."""


@dataclass
class Args:
    """The online loop: selectors (uniform, disagreement, regret-aware) × models (partial return, regret,
    greedy Â*), true scaled return against queries used."""

    env: str = "delivery_env/Delivery-v0"
    """A Gymnasium env id: a tabular one with exact evaluation (the delivery task, default) or any env
    with discrete actions and Box/Discrete observations (CartPole-v1, Acrobot-v1)."""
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
    teacher: Literal["regret", "partial_return", "human"] = "regret"
    """The synthetic teacher (noiseless), or "human": people answer through --queue."""
    queue: Path | None = None
    """With --teacher human: the study database the queries are posted to (serve it with
    `train.py elicit --db DB --queue`)."""
    answer_timeout: float | None = None
    """With --teacher human: seconds after a round's queries are posted after which the loop goes on
    with the answers it has (unanswered pairs count as asked, not labelled). Default: no timeout."""
    proceed_at: float = 1.0
    """With --teacher human: the fraction of a round's queries whose answers let the loop go on before
    the timeout (1 = all of them)."""
    poll_seconds: float = 2.0
    """With --teacher human: seconds between two looks at the answers."""
    n_rounds: int | None = None
    """Rounds of the query schedule (default 8, 6 on a non-tabular env; 3 with --quick)."""
    n_members: int | None = None
    """Ensemble members (default 4, 3 on a non-tabular env; 2 with --quick)."""
    oracle: Path | None = None
    """Non-tabular env: the regret teacher's oracle folder (peers.q_mlp arrays or a train_dqn_oracle
    folder); default: a DQN trained once into OUT/oracle."""
    agent: Literal["ppo", "dqn"] = "ppo"
    """Non-tabular env: the SB3 agent trained each round on the learned reward."""
    agent_steps: int | None = None
    """Non-tabular env: agent env steps per round (default 3000; 512 with --quick)."""
    eval_episodes: int | None = None
    """Non-tabular env: episodes of each true-return evaluation (default 10; 2 with --quick)."""
    initial_fraction: float | None = None
    """Share of the queries asked in round 0 (default 0.25, 0.1 on a non-tabular env)."""
    verbose: bool = False
    """Print every round."""
    quick: bool = False
    """A small version for tests and CI."""


def run_env(args: Args) -> int:
    given = {
        "queries": args.queries, "n_rounds": args.n_rounds, "n_members": args.n_members,
        "agent_steps": args.agent_steps, "eval_episodes": args.eval_episodes,
        "initial_fraction": args.initial_fraction,
    }  # fmt: skip
    values = {
        **(ENV_QUICK if args.quick else {"queries": 200}),
        **{k: v for k, v in given.items() if v is not None},
    }
    settings = EnvOnlineSettings(
        env_id=args.env,
        seeds=tuple(range(args.seed, args.seed + pick(args.seeds, args.quick, default=3, quick_default=1))),
        methods=tuple(args.methods)
        if args.methods
        else (QUICK_METHODS if args.quick else ENV_DEFAULT_METHODS),
        teacher=args.teacher,
        oracle_dir=None if args.oracle is None else str(args.oracle),
        agent=args.agent,
        **values,  # type: ignore[arg-type]
    )
    out = args.out or Path("runs/online-env-quick" if args.quick else "runs/online-env")
    results = run_env_online(settings, out, verbose=int(args.verbose), progress=print)
    width = max(len(m) for m in results["methods"])
    for name, row in results["methods"].items():
        print(f"{name:<{width}}  true return {row['true_return']:.1f} ± {row['true_return_std']:.1f}")
    print(f"oracle {results['oracle_return']:.1f}, random {results['random_return']:.1f}")
    print(f"wrote {out / 'results.json'} and {out / 'curves.png'}")
    return 0


def _human_teacher(args: Args, segment_length: int) -> QueueTeacher | None:
    """The queue teacher of ``--teacher human`` (None for a synthetic teacher)."""
    if args.teacher != "human":
        if args.queue is not None:
            raise ValueError("--queue: only with --teacher human")
        return None
    if args.queue is None:
        raise ValueError("--teacher human: name the study database people answer through with --queue DB")
    if args.queue.is_dir():
        raise ValueError(f"--queue {args.queue}: is a directory, expected a study database file")
    from elicitation.queue import StudyQueue
    from rlhf.teachers import QueueTeacher

    if args.answer_timeout is not None and not args.answer_timeout >= 0:
        raise ValueError(f"--answer-timeout: expected seconds >= 0, got {args.answer_timeout}")
    if not 0 < args.proceed_at <= 1:
        raise ValueError(f"--proceed-at: expected a fraction in (0, 1], got {args.proceed_at}")
    if not args.poll_seconds > 0:
        raise ValueError(f"--poll-seconds: expected seconds > 0, got {args.poll_seconds}")
    return QueueTeacher(
        StudyQueue(args.queue, segment_length=segment_length),
        timeout_s=args.answer_timeout,
        proceed_at=args.proceed_at,
        poll_s=args.poll_seconds,
        progress=lambda line: print(line, flush=True),
    )


def run(args: Args) -> int:
    if args.queue is not None and args.teacher != "human":
        raise ValueError("--queue: only with --teacher human")
    if not is_tabular_env(args.env):
        if args.teacher == "human":
            raise ValueError(
                f"--teacher human: people answer through the delivery study app, so only on the delivery "
                f"task, not {args.env}"
            )
        return run_env(args)
    quick = args.quick
    human = args.teacher == "human"
    default_methods = ("regret_aware_regret",) if human else (QUICK_METHODS if quick else DEFAULT_METHODS)
    settings = OnlineSettings(
        env_id=args.env,
        queries=pick(args.queries, quick, default=200, quick_default=24),
        seeds=tuple(
            range(args.seed, args.seed + pick(args.seeds, quick, default=1 if human else 5, quick_default=1))
        ),
        methods=tuple(args.methods) if args.methods else default_methods,
        teacher=args.teacher,
        n_rounds=pick(args.n_rounds, quick, default=8, quick_default=3),
        n_members=pick(args.n_members, quick, default=4, quick_default=2),
        **({} if args.initial_fraction is None else {"initial_fraction": args.initial_fraction}),
        **({"first_round_steps": 200} if quick else {}),
    )
    out = args.out or Path("runs/online-quick" if quick else "runs/online")
    teacher = _human_teacher(args, settings.segment_length)
    if teacher is not None:
        print(
            f"posting each round's queries to {args.queue}; serve them with: "
            f"python train.py elicit --db {args.queue} --queue",
            flush=True,
        )
    results = run_online(settings, out, verbose=int(args.verbose), progress=print, teacher=teacher)
    width = max(len(m) for m in results["methods"])
    for name, row in results["methods"].items():
        print(f"{name:<{width}}  scaled return {row['true_return']:.3f} ± {row['true_return_std']:.3f}")
    print(f"wrote {out / 'results.json'} and {out / 'curves.png'}")
    return 0
