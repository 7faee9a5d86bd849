#!/usr/bin/env bash
# Install tello-npe and everything it needs (flight, twin, training, tests)
# into the active Python environment (a virtual environment is expected).
#
# OpenCV: djitellopy 2.5.0 declares `opencv-python`, the GUI build, which
# needs libGL and X libraries that a headless lab PC or CI machine may lack,
# and which shares the `cv2` package directory with `opencv-python-headless`.
# djitellopy never imports cv2 itself, so we install the headless build only:
# pip installs djitellopy's opencv-python, then we remove it and lay the
# headless build's files down again. `pip check` will name the missing
# opencv-python; that is expected (see README, "OpenCV").
set -euo pipefail
cd "$(dirname "$0")/.."

python -m pip install --disable-pip-version-check -e ".[dev]"

if python -m pip show --disable-pip-version-check opencv-python >/dev/null 2>&1; then
    headless=$(python -c "import importlib.metadata as m; print(m.version('opencv-python-headless'))")
    python -m pip uninstall --disable-pip-version-check -y opencv-python
    python -m pip install --disable-pip-version-check --force-reinstall --no-deps \
        "opencv-python-headless==${headless}"
fi

python - <<'PY'
import importlib.metadata as md
import cv2, torch
cuda = sorted(d.metadata["Name"] for d in md.distributions()
              if d.metadata["Name"] and d.metadata["Name"].lower().startswith(("nvidia-", "triton", "cuda")))
if cuda:
    raise SystemExit(f"install pulled CUDA packages: {', '.join(cuda)}")
gui = [n for n in ("opencv-python", "opencv-contrib-python") if any(
    d.metadata["Name"] == n for d in md.distributions())]
if gui:
    raise SystemExit(f"GUI OpenCV still installed: {gui}")
print(f"tello-npe installed: torch {torch.__version__} (CUDA: {torch.version.cuda}), "
      f"cv2 {cv2.__version__} headless, no CUDA packages")
PY
