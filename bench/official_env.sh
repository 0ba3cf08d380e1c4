#!/usr/bin/env bash
# A Python environment for the official DP3 code, for bench/official_dp3.py (nothing of it enters dp3-toolkit).
# Usage: bash bench/official_env.sh DIR  — clones nothing: put (or fetch) a checkout of YanjieZe/3D-Diffusion-Policy
# at DIR/src first; makes DIR/venv with the official code's dependencies (zarr 2.12 as its INSTALL.md pins, the
# current diffusers' schedulers, torch 2.13.0 CPU as ours).
set -euo pipefail
dir="$1"
[[ -d "$dir/src/3D-Diffusion-Policy" ]] || { echo "no checkout at $dir/src/3D-Diffusion-Policy" >&2; exit 1; }
py="${PYTHON:-python3.11}"
[[ -x "$dir/venv/bin/python" ]] || "$py" -m venv "$dir/venv"
pip=("$dir/venv/bin/python" -m pip --disable-pip-version-check -q)
"${pip[@]}" install torch==2.13.0
"${pip[@]}" install "zarr==2.12.0" "numcodecs==0.11.0" "numpy==1.26.4" "numba==0.60.0" "einops==0.8.2" \
  "termcolor==3.4.0" "dill==0.4.1" "hydra-core==1.3.2" "omegaconf==2.3.0" "diffusers==0.43.0" "tqdm==4.70.1"
echo "official DP3 environment in $dir/venv"
