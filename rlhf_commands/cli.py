"""The command line: ``python train.py`` in a checkout, ``regret-rlhf`` after ``pip install``.

    regret-rlhf                     # the main job on the delivery task (see --help)
    regret-rlhf <command> ...       # an experiment; `regret-rlhf --help` lists them

User mistakes (bad flags, bad data, missing files, a run folder of another command or in use) end
with one ``error:`` line and exit code 2; Ctrl-C ends with one ``interrupted: …`` line saying what is
kept and exit code 130 (143 for SIGTERM). Set ``RLHF_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import importlib
import os
import sys

# name -> (module with `Args` and `run(args)`, one-line summary)
COMMANDS: dict[str, tuple[str, str]] = {
    "main": ("rlhf_commands.main_job", "the main job (the default): learn Â* and r̂, compare behaviours"),
    "likelihood": (
        "rlhf_commands.likelihood",
        "held-out cross-entropy of partial return vs regret on preference data (Tables 1–2)",
    ),
    "elicit": (
        "rlhf_commands.elicit",
        "serve a preference-elicitation study in the browser (NO-STATS / Σr / REGRET)",
    ),
    "elicit-export": (
        "rlhf_commands.elicit_export",
        "export a study database to <condition>.npz preference datasets",
    ),
    "sweep": (
        "rlhf_commands.sweep",
        "Fig. 7: regret vs partial return learning r̂ on random MDPs, by dataset size",
    ),
    "human": ("rlhf_commands.human", "Figs. 6, 12: learning r̂ from partitions of each human UI condition"),
    "absorbing": (
        "rlhf_commands.absorbing",
        "Figs. 8–9: Â* learned with vs without absorbing-state transitions",
    ),
    "shaping": (
        "rlhf_commands.shaping",
        "Fig. 10: Q-learning with r, A*_r and Â*_r as reward (AAC, Wilcoxon)",
    ),
    "ablation-s7": (
        "rlhf_commands.ablation_s7",
        "§7 ablation: authors' protocol → ours one difference at a time (Figs. 9–10)",
    ),
    "advantage-vs-reward": (
        "rlhf_commands.advantage_vs_reward",
        "§7.3: greedy Â* vs greedy Q*_{r=Â*} vs shifted Â*",
    ),
    "neural": (
        "rlhf_commands.neural",
        "any Gymnasium env: greedy Â* vs PPO on neural r̂ (partial return, regret) vs PPO on the true reward",
    ),
    "online": (
        "rlhf_commands.online",
        "the online loop: query selectors × preference models, return vs queries",
    ),
}


def _program() -> str:
    """How the user called us: ``regret-rlhf`` (the console script) or ``python train.py``."""
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return name if name.startswith("regret-rlhf") else "python train.py"


def _usage() -> str:
    program = _program()
    lines = [f"usage: {program} [COMMAND] [FLAGS]", "", "commands:"]
    width = max(len(n) for n in COMMANDS)
    lines += [f"  {name:<{width}}  {summary}" for name, (_, summary) in COMMANDS.items()]
    lines += ["", f"With no command, runs `main`. `{program} COMMAND --help` explains every flag."]
    return "\n".join(lines)


class _ParseError(Exception):
    pass


def _parse_quietly(tyro, args_type, argv, prog):  # type: ignore[no-untyped-def]
    """Parse flags with tyro; turn its boxed error message into one line (a :class:`_ParseError`)."""
    import contextlib
    import io
    import re

    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
            return tyro.cli(args_type, args=argv, prog=prog)
    except SystemExit as e:
        if not e.code:
            raise
        # tyro prints a box: title, separator, message, separator, hints. Keep title + message.
        rows = [re.sub(r"^[\s│╭╰]+|[\s│╮╯]+$", "", ln) for ln in buf.getvalue().splitlines()]
        blocks: list[list[str]] = [[]]
        for row in rows:
            if re.fullmatch(r"[-─━╭╰╮╯ ]{5,}.*?[-─━ ]*", row) and set(row) <= set("-─━╭╰╮╯ "):
                blocks.append([])
            elif row:
                blocks[-1].append(row)
        title = " ".join(blocks[0]) if blocks[0] else "invalid flags"
        body = blocks[1] if len(blocks) > 1 else []
        if title.lower().startswith("required"):
            flags = [ln.split()[0] for ln in body if ln.startswith("--")]
            msg = f"missing required flag(s): {', '.join(flags)}"
        else:
            msg = " ".join(body) or title
        raise _ParseError(re.sub(r"\s+", " ", msg).strip().rstrip(".")) from None


def main(argv: list[str] | None = None) -> int:
    """Run one command; return its exit code (0, 2 for a user's mistake, 128 + signal when stopped)."""
    try:
        return _main(argv)
    except KeyboardInterrupt as e:
        if os.environ.get("RLHF_DEBUG"):
            raise
        from rlhf.experiments.runner import RunInterrupted

        print(str(e) if isinstance(e, RunInterrupted) else "interrupted", file=sys.stderr, flush=True)
        return 128 + int(getattr(e, "signum", 2))
    except BrokenPipeError:  # the reader went away (`--help | head`): quietly, as a Unix tool does
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush does not fail too
        return 128 + 13


def _main(argv: list[str] | None) -> int:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    name = "main"
    if argv and argv[0] in COMMANDS:
        name = argv.pop(0)
    elif argv and not argv[0].startswith("-"):
        print(f"error: unknown command {argv[0]!r}; expected one of {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    if name == "main" and argv[:1] in (["-h"], ["--help"]):
        print(_usage() + "\n")
    module = importlib.import_module(COMMANDS[name][0])
    program = _program()
    prog = f"{program.removeprefix('python ')} {name}".replace(" main", "")
    if any(a in ("-h", "--help") for a in argv):
        args = tyro.cli(module.Args, args=argv, prog=prog)  # prints the help and exits 0
    else:
        try:
            args = _parse_quietly(tyro, module.Args, argv, prog)
        except _ParseError as e:
            see = f"python {prog}" if program.startswith("python ") else prog
            print(f"error: {e}; see `{see} --help`", file=sys.stderr)
            return 2
    try:
        result = module.run(args)
    except (ValueError, OSError, KeyError) as e:
        if os.environ.get("RLHF_DEBUG"):
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"error: {msg}", file=sys.stderr)
        return 2
    return int(result or 0)
