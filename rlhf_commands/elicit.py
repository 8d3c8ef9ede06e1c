"""``train.py elicit``: run a preference-elicitation study in the browser (thesis §3.3, §9).

Serves the app of :mod:`elicitation` with waitress (a production WSGI server: a fixed pool of worker
threads, idle connections closed after a timeout, bounded headers and bodies) on localhost by default,
and prints the participant link and the researcher's summary link (with the token).
``train.py elicit-export`` (:mod:`rlhf_commands.elicit_export`) turns the database into datasets.
With ``--queue`` the pairs are the pending queries of an online loop
(``train.py online --teacher human --queue DB``, :mod:`elicitation.queue`), served as they are posted.
"""

from __future__ import annotations

import logging
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    from elicitation import PairPool
    from elicitation.queue import QueuePairs
    from elicitation.server import ServerSettings

LOOPBACK = ("127.0.0.1", "localhost", "::1")
WILDCARD = ("0.0.0.0", "::", "")


@dataclass
class Args:
    """Serve a preference-elicitation study: instructions, an optional comprehension check, then segment
    pairs on the delivery board under the NO-STATS, Σr or REGRET condition; answers go to --db."""

    db: Path
    """SQLite file of the study (created if missing; reopened to continue a study)."""
    condition: Literal["no-stats", "sum-of-rewards", "regret", "random"] = "random"
    """Interface condition of every participant, or "random": each new participant gets one of the
    three, block-balanced and seeded."""
    pairs: Path | None = None
    """A PreferenceDataset .npz whose pairs are shown (labels ignored). Default: pairs sampled on the
    delivery task with rlhf.segments.sample_pairs."""
    queue: bool = False
    """Serve the pending queries of an online loop instead of a fixed pool: run
    `train.py online --teacher human --queue DB` with the same database; each participant gets the
    loop's unanswered pairs one at a time, as they are posted (at most --n-pairs)."""
    n_pairs: int = 40
    """Pairs shown to each participant (distinct pairs from the pool; with --queue the most one
    participant answers)."""
    pool_size: int = 1000
    """Number of pairs to sample for the pool when --pairs is not given."""
    seed: int = 0
    """Seed of the sampled pool and of the condition and pair assignment."""
    comprehension_check: bool = True
    """Participants must answer a short quiz on the money rules correctly before the pairs."""
    counterbalance: bool = True
    """Show each pair's two segments in random left/right order."""
    completion_code: str | None = None
    """The code shown at the end to every participant, e.g. your Prolific study's completion code.
    Default: a random code for each participant (stored with them)."""
    completion_url: str | None = None
    """Where the last page sends participants, e.g.
    https://app.prolific.com/submissions/complete?cc=CODE ({completion_code} in it is replaced by the
    participant's code)."""
    token: str | None = None
    """Researcher token for the summary and export pages (default: a new random one, printed)."""
    host: str = "127.0.0.1"
    """Address to listen on. The default is reachable only from this machine; use 0.0.0.0 (with
    --allowed-host) or the machine's address deliberately to let others connect, ideally behind an
    HTTPS reverse proxy."""
    port: int = 8000
    """TCP port (0 picks a free one)."""
    allowed_host: tuple[str, ...] = ()
    """Host names participants' browsers may use to reach the server (the Host header; port ignored;
    .example.org also allows its subdomains). Always allowed: localhost and the --host address.
    Required with --host 0.0.0.0. "*" allows any (only behind a proxy that checks the Host)."""
    threads: int = 8
    """Worker threads running requests (a fixed pool; slow or idle connections do not take one)."""
    connection_limit: int = 1000
    """Most connections open at once; more wait in the listen backlog until one closes (the open-files
    limit is raised for them, or this lowered with a warning)."""
    channel_timeout: int = 30
    """Seconds a connection may stay idle (nothing received, no request running) before it is closed."""
    max_body_bytes: int = 16384
    """Largest accepted request body; larger requests get 413 (before the body is read)."""
    trusted_proxy: str | None = None
    """Address of your reverse proxy (e.g. 127.0.0.1): its X-Forwarded-For/-Proto headers are believed,
    so the per-client rate limit sees the participants' addresses."""
    new_participants_per_minute: int = 120
    """New participants per minute, all clients together (also the burst allowed); more get HTTP 429
    with Retry-After. 0 = no limit."""
    new_participants_per_minute_per_ip: int = 20
    """New participants per minute from one client address (also the burst). 0 = no limit."""
    access_log: bool = True
    """Log one line per request to stderr (participant ids and query values redacted)."""
    dry_run: bool = False
    """Create or check the database and print the links, then exit without serving."""


def _allowed_hosts(args: Args) -> tuple[str, ...] | None:
    """The Host names the app accepts (``None``: any)."""
    if "*" in args.allowed_host:
        return None
    hosts = list(args.allowed_host)
    if args.host in WILDCARD:
        if not hosts:
            raise ValueError(
                f"--host {args.host or '(all)'} listens on every interface: name the host names participants "
                "will use with --allowed-host (e.g. --allowed-host 192.168.1.20 or study.example.org)"
            )
    elif args.host not in LOOPBACK:
        hosts.append(f"[{args.host}]" if ":" in args.host else args.host)
    from elicitation.app import LOOPBACK_HOSTS

    return (*LOOPBACK_HOSTS, *hosts)


def _shown_host(args: Args) -> str:
    if args.host in LOOPBACK:
        return "localhost"
    if args.host in WILDCARD:
        named = [h for h in args.allowed_host if h != "*" and not h.startswith(".")]
        return named[0] if named else "THIS-MACHINE"
    return f"[{args.host}]" if ":" in args.host else args.host


def _check_flags(args: Args) -> None:
    if args.n_pairs < 1:
        raise ValueError(f"--n-pairs: expected at least 1, got {args.n_pairs}")
    if args.max_body_bytes < 1024:
        raise ValueError(f"--max-body-bytes: expected at least 1024, got {args.max_body_bytes}")
    if args.token is not None and len(args.token) < 16:
        raise ValueError("--token: expected at least 16 characters")
    for flag, value in (
        ("--new-participants-per-minute", args.new_participants_per_minute),
        ("--new-participants-per-minute-per-ip", args.new_participants_per_minute_per_ip),
    ):
        if value < 0:
            raise ValueError(f"{flag}: expected a whole number >= 0 (0 = no limit), got {value}")


def _server_settings(args: Args) -> ServerSettings:
    from elicitation.server import ServerSettings

    try:
        return ServerSettings(
            host=args.host,
            port=args.port,
            threads=args.threads,
            connection_limit=args.connection_limit,
            channel_timeout_s=args.channel_timeout,
            trusted_proxy=args.trusted_proxy,
            access_log=args.access_log,
        )
    except ValueError as e:
        raise ValueError(f"--{str(e).replace('_s:', ':').replace('_', '-')}") from None


def _pool(args: Args) -> tuple[PairPool | QueuePairs, str]:
    """The pair pool (from ``--pairs`` or sampled, or the queue) and a description of where it came from."""
    from elicitation import PairPool

    if args.queue:
        from elicitation.queue import QueuePairs

        if args.pairs is not None:
            raise ValueError("--pairs: not with --queue (the pairs come from the online loop)")
        return QueuePairs.for_database(args.db), "the online loop's queue"
    if args.pairs is not None:
        pool = PairPool.from_dataset(args.pairs)
        source = str(args.pairs)
    else:
        if args.pool_size < args.n_pairs:
            raise ValueError(f"--pool-size {args.pool_size} is smaller than --n-pairs {args.n_pairs}")
        pool = PairPool.sample(args.pool_size, np.random.default_rng(args.seed))
        source = f"sample_pairs(delivery_task, n={args.pool_size}, seed={args.seed})"
    if args.n_pairs > len(pool):
        raise ValueError(f"--n-pairs {args.n_pairs} is more than the {len(pool)} pairs in {source}")
    return pool, source


def _report(
    args: Args,
    port: int,
    n_pool: int,
    conditions: Sequence[str],
    token: str,
    allowed_hosts: Sequence[str] | None,
) -> None:
    """The links (participant, summary), what to run afterwards, and warnings about exposure."""
    base = f"http://{_shown_host(args)}:{port}"
    if args.queue:
        print(
            f"study database : {args.db}  (pairs from the online loop's queue, at most {args.n_pairs} per participant)"
        )
    else:
        print(f"study database : {args.db}  ({n_pool} pairs in the pool, {args.n_pairs} per participant)")
    print(
        f"conditions     : {', '.join(conditions)}; comprehension check {'on' if args.comprehension_check else 'off'}"
    )
    print(f"participant link: {base}/")
    print(f"summary (keep private): {base}/summary?token={token}")
    print(f"export afterwards: python train.py elicit-export --db {args.db} --out DIR")
    if args.host not in LOOPBACK:
        print(
            f"warning: listening on {args.host or 'every interface'}: anyone who can reach this machine on "
            f"port {port} can take part",
            file=sys.stderr,
        )
    if allowed_hosts is None:
        print("warning: --allowed-host '*': any Host header is accepted", file=sys.stderr)


def run(args: Args) -> int:
    from elicitation import CONDITIONS, create_app
    from elicitation.app import check_completion
    from elicitation.server import make_server

    _check_flags(args)
    settings = _server_settings(args)
    allowed_hosts = _allowed_hosts(args)
    check_completion(args.completion_code, args.completion_url)
    pool, source = _pool(args)
    token = args.token if args.token is not None else secrets.token_urlsafe(24)
    conditions = CONDITIONS if args.condition == "random" else (args.condition,)
    app = create_app(
        args.db,
        pool,
        conditions,
        token,
        n_pairs=args.n_pairs,
        seed=args.seed,
        comprehension_check=args.comprehension_check,
        counterbalance=args.counterbalance,
        max_content_length=args.max_body_bytes,
        pairs_source=source,
        allowed_hosts=allowed_hosts,
        participants_per_minute=args.new_participants_per_minute,
        participants_per_minute_per_client=args.new_participants_per_minute_per_ip,
        completion_code=args.completion_code,
        completion_url=args.completion_url,
    )
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("elicitation.access").setLevel(logging.INFO)
    server = None if args.dry_run else make_server(app, settings)
    port = args.port if server is None else server.port
    _report(args, port, 0 if args.queue else len(pool), conditions, token, allowed_hosts)
    sys.stdout.flush()
    if server is None:
        return 0
    print(
        f"serving with waitress ({args.threads} threads, idle connections closed after "
        f"{args.channel_timeout} s); press Ctrl-C to stop",
        flush=True,
    )
    server.run_until_stopped()
    print("stopped")
    return 0
