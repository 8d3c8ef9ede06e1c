"""Peak memory of refusing a deflate bomb: ``PreferenceDataset.load`` on a small ``.npz`` whose
``labels`` member inflates to ``--megabytes`` of zeros.

    python benchmarks/hostile_inputs.py                    # this checkout
    python benchmarks/hostile_inputs.py --code ../main     # another checkout, for comparison

Each load runs in a fresh process; the peak resident memory (``ru_maxrss``) of that process is
printed next to the peak of a process that only imports the loader, so the difference is what the
file cost.
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import resource, sys, time
sys.path.insert(0, sys.argv[1])
from rlhf.datasets import PreferenceDataset
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
try:
    PreferenceDataset.load(sys.argv[2])
    outcome = "loaded"
except Exception as e:
    outcome = f"{type(e).__name__}: {str(e)[-90:]}"
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(f"{base / 1024:.0f} {peak / 1024:.0f} {time.perf_counter() - t0:.3f} {outcome}")
"""


def bomb(path: Path, megabytes: int) -> None:
    """A valid dataset except ``labels.npy``: a header for ``megabytes`` MiB of float64 and that many
    zero bytes, deflated at level 9 (about 1000:1)."""
    n = 4
    arrays = {
        "format_version": np.array(1),
        "first_states": np.zeros((n, 4), np.int64),
        "first_actions": np.zeros((n, 3), np.int64),
        "second_states": np.zeros((n, 4), np.int64),
        "second_actions": np.zeros((n, 3), np.int64),
        "metadata": np.array([json.dumps({})]),
    }
    nbytes = megabytes << 20
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for key, value in arrays.items():
            buf = io.BytesIO()
            np.save(buf, value)
            zf.writestr(f"{key}.npy", buf.getvalue())
        with zf.open("labels.npy", "w", force_zip64=True) as f:
            header = f"{{'descr': '<f8', 'fortran_order': False, 'shape': ({nbytes // 8},), }}".encode()
            header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
            f.write(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header)
            chunk = bytes(1 << 20)
            for _ in range(megabytes):
                f.write(chunk)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--megabytes", type=int, default=640, help="inflated size of the bomb's member")
    parser.add_argument("--code", type=Path, default=ROOT, help="checkout whose loader to measure")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bomb.npz"
        bomb(path, args.megabytes)
        print(
            f"bomb: {path.stat().st_size / 1024:.0f} KiB on disk, {args.megabytes} MiB inflated; code: {args.code}"
        )
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(args.code.resolve()), str(path)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split(maxsplit=3)
        base, peak, seconds, outcome = float(out[0]), float(out[1]), float(out[2]), out[3].strip()
        print(f"peak RSS {peak:.0f} MB (after imports {base:.0f} MB: +{peak - base:.0f} MB), {seconds:.3f} s")
        print(f"outcome: {outcome}")


if __name__ == "__main__":
    main()
