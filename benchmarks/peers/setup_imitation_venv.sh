#!/usr/bin/env bash
# Create the peer-benchmark venv for HumanCompatibleAI/imitation, OUTSIDE the repository.
#
#   bash benchmarks/peers/setup_imitation_venv.sh [VENV_DIR]      (default /work/venv-imitation)
#
# imitation==1.0.1 pins gymnasium 0.29.1 and stable-baselines3 2.2.1, which conflict with the
# project's gymnasium>=1.0 / stable-baselines3>=2.3, so it never shares the project's venv.
# torch==2.13.0 is installed first (the CPU build on disk), so imitation's unpinned "torch>=1.4"
# is already satisfied and pip never fetches another torch. numpy is held below 2: gymnasium 0.29.1's
# Acrobot-v1 calls np.float_, removed in numpy 2.0 (AttributeError on the first step), and imitation
# 1.0.1 does not bound numpy itself; pandas (imported by SB3) is then held below 3, which needs numpy 2.
# The script ends by writing VENV_DIR/peer-versions.txt (python, torch, imitation, gymnasium, SB3).
set -euo pipefail
V="${1:-/work/venv-imitation}"
case "$V" in
  /work/wt-*|/work/main*) echo "setup_imitation_venv.sh: $V is inside a repository; expected a path outside it" >&2; exit 2;;
esac
python3 -m venv "$V"
"$V/bin/pip" install -q --upgrade pip
"$V/bin/pip" install -q torch==2.13.0
"$V/bin/pip" install -q imitation==1.0.1 "numpy<2" "pandas<3"
"$V/bin/python" - <<'PY' | tee "$V/peer-versions.txt"
import platform, torch, imitation, gymnasium, stable_baselines3, numpy, pandas
print(f"python {platform.python_version()}")
print(f"torch {torch.__version__}")
print(f"imitation {imitation.__version__}")
print(f"gymnasium {gymnasium.__version__}")
print(f"stable-baselines3 {stable_baselines3.__version__}")
print(f"numpy {numpy.__version__}")
print(f"pandas {pandas.__version__}")
PY
