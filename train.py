#!/usr/bin/env python
"""The command people run (the same as ``regret-rlhf`` after ``pip install``).

    python train.py                 # the main job on the delivery task (see --help)
    python train.py <command> ...   # an experiment; `python train.py --help` lists them

User mistakes (bad flags, bad data, missing files) end with one ``error:`` line and exit code 2;
Ctrl-C ends with one ``interrupted: …`` line and exit code 130. Set ``RLHF_DEBUG=1`` to see the
traceback instead. The dispatcher lives in :mod:`rlhf_commands.cli`.
"""

from __future__ import annotations

import sys

from rlhf_commands.cli import COMMANDS, main

__all__ = ["COMMANDS", "main"]

if __name__ == "__main__":
    sys.exit(main())
