#!/usr/bin/env bash
# Install tello-npe and everything it needs (flight, twin, training, tests)
# into the active Python environment (a virtual environment is expected).
#
# PyTorch: torch==2.13.0 from PyTorch's CPU wheel index when that index
# answers (a plain package index resolves torch to the CUDA build: a 500 MB
# wheel plus nvidia-* and triton, which a CPU-only drone lab PC never uses);
# otherwise from the package index pip is configured with (on this project's
# machines that holds the CPU build on disk). Either way the result is checked,
# and a CUDA build is reported as a note, not a failure: it works, it is big.
#
# OpenCV: djitellopy 2.5.0 declares `opencv-python`, the GUI build, which
# needs libGL and X libraries that a headless lab PC or CI machine may lack,
# and which shares the `cv2` package directory with `opencv-python-headless`.
# djitellopy never imports cv2 itself, so we install the headless build only:
# pip installs djitellopy's opencv-python, then we remove it and lay the
# headless build's files down again. `pip check` will name the missing
# opencv-python; that is expected (see README, "OpenCV").
#
# `bash scripts/install.sh --flight`: the lab PC that only flies. The package
# without extras (no torch, no PyBullet, no test tools), the same OpenCV step.
set -euo pipefail
cd "$(dirname "$0")/.."
flight_only=0
case "${1:-}" in
    --flight) flight_only=1 ;;
    "") ;;
    *) echo "install.sh: unknown option '$1' (the only one is --flight: flight only, no torch or PyBullet)" >&2; exit 2 ;;
esac

TORCH="torch==2.13.0"
CPU_INDEX="${TELLO_NPE_TORCH_INDEX:-https://download.pytorch.org/whl/cpu}"
pip_install() { python -m pip install --disable-pip-version-check "$@"; }

if [ "$flight_only" -eq 0 ] && ! python -c "import torch" >/dev/null 2>&1; then
    if python - "$CPU_INDEX" <<'PY'
import sys, urllib.request
try:
    urllib.request.urlopen(sys.argv[1].rstrip("/") + "/torch/", timeout=5)
except Exception:
    sys.exit(1)
PY
    then
        echo "install: torch from PyTorch's CPU index ($CPU_INDEX)"
        pip_install "$TORCH" --index-url "$CPU_INDEX"
    else
        echo "install: PyTorch's CPU index ($CPU_INDEX) does not answer; torch comes from the configured package index"
    fi
fi

if [ "$flight_only" -eq 1 ]; then pip_install -e .; else pip_install -e ".[dev]"; fi

if python -m pip show --disable-pip-version-check opencv-python >/dev/null 2>&1; then
    headless=$(python -c "import importlib.metadata as m; print(m.version('opencv-python-headless'))")
    python -m pip uninstall --disable-pip-version-check -y opencv-python
    pip_install --force-reinstall --no-deps "opencv-python-headless==${headless}"
fi

if [ "$flight_only" -eq 1 ]; then
    python -c "import cv2, onnxruntime, zenoh, djitellopy; print(f'tello-npe installed for flight: cv2 {cv2.__version__} headless, no torch, no PyBullet')"
    exit 0
fi

python - <<'PY'
import importlib.metadata as md
import cv2, torch
cuda = sorted(d.metadata["Name"] for d in md.distributions()
              if d.metadata["Name"] and d.metadata["Name"].lower().startswith(("nvidia-", "triton", "cuda")))
gui = [n for n in ("opencv-python", "opencv-contrib-python") if any(
    d.metadata["Name"] == n for d in md.distributions())]
if gui:
    raise SystemExit(f"GUI OpenCV still installed: {gui}")
print(f"tello-npe installed: torch {torch.__version__} (CUDA: {torch.version.cuda}), cv2 {cv2.__version__} headless")
if cuda:
    print(f"note: torch is a CUDA build, with {', '.join(cuda)} (several GB). It runs on the CPU too; for the CPU "
          f"build: pip uninstall -y torch {' '.join(cuda)} && pip install torch==2.13.0 "
          f"--index-url https://download.pytorch.org/whl/cpu")
else:
    print("no CUDA packages")
PY
