#!/usr/bin/env bash
# Sets up dp3-toolkit on a fresh Debian machine with Python 3.11: the system packages it needs, a virtualenv in
# .venv, PyTorch 2.13.0 (CPU) first, the locked Python packages, then the project in editable mode.
# --test also installs Chromium for the browser tests, downloads PyPI's `dataset` into .wheelhouse for the packaging
# test, a zarr 2.12 environment (.venv-zarr2) for the interop test,
# a pyrealsense2 2.57 environment (.venv-rs257) that writes an old-format .bag for the playback test,
# a MediaPipe environment (.venv-hand: the 'hand' extra, whose protobuf<5 cannot share .venv with onnx) for the
# hand-tracking test on a real video, and a LeRobot environment (.venv-lerobot: lerobot-dataset 0.4.4 pins
# opencv<4.13) with Debian's FFmpeg libraries for its video decoder, for the LeRobot export/import test.
set -euo pipefail
cd "$(dirname "$0")/.."

pkgs=(libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1)
if [[ "${1:-}" == "--test" ]]; then
  pkgs+=(chromium libavutil57 libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6 libswresample4)
fi
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  sudo=""
  if [[ $(id -u) -ne 0 ]]; then sudo="sudo"; fi
  echo "installing system packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

py="${PYTHON:-python3.11}"
command -v "$py" >/dev/null || py=python3
[[ -x .venv/bin/python ]] || "$py" -m venv .venv
pip=(.venv/bin/python -m pip --disable-pip-version-check -q)
"${pip[@]}" install torch==2.13.0
"${pip[@]}" install -r .ci/requirements.lock
"${pip[@]}" install --no-deps --no-build-isolation -e . 2>/dev/null || "${pip[@]}" install --no-deps -e .
if [[ "${1:-}" == "--test" && ! -x .venv-zarr2/bin/python ]]; then
  # The official DP3 code's zarr stack, to prove that it reads our datasets (tests/test_store.py).
  "$py" -m venv .venv-zarr2
  .venv-zarr2/bin/python -m pip --disable-pip-version-check -q install "zarr==2.12.0" "numcodecs==0.11.0" "numpy==1.26.4"
fi
if [[ "${1:-}" == "--test" ]]; then
  # PyPI's `dataset` (whose import name our dataset/ folder must not shadow) for tests/test_packaging.py, which
  # installs it with our wheel into a fresh virtual environment without reaching the network.
  "${pip[@]}" download --no-deps -d .wheelhouse -r .ci/requirements-wheel.lock
fi
if [[ "${1:-}" == "--test" && ! -f .venv-rs257/.complete ]]; then
  # pyrealsense2 2.57.7, the last SDK that writes ROS1 .bag recordings, to prove that ours plays them back.
  "$py" -m venv .venv-rs257
  .venv-rs257/bin/python -m pip --disable-pip-version-check -q install -r .ci/requirements-rs257.lock && touch .venv-rs257/.complete
fi
if [[ "${1:-}" == "--test" && ! -f .venv-hand/.complete ]]; then
  "$py" -m venv .venv-hand
  hpip=(.venv-hand/bin/python -m pip --disable-pip-version-check -q)
  "${hpip[@]}" install -r .ci/requirements-hand.lock
  "${hpip[@]}" install --force-reinstall --no-deps opencv-python-headless==5.1.0.95  # over contrib's GUI build
  "${hpip[@]}" install --no-deps -e . && touch .venv-hand/.complete
fi
if [[ "${1:-}" == "--test" && ! -f .venv-lerobot/.complete ]]; then
  # LeRobot's own LeRobotDataset class opens our exports and writes a dataset for the import test (tests/test_lerobot.py).
  "$py" -m venv .venv-lerobot
  .venv-lerobot/bin/python -m pip --disable-pip-version-check -q install -r .ci/requirements-lerobot.lock \
    && touch .venv-lerobot/.complete
fi
echo "dp3-toolkit is set up in .venv"
