#!/usr/bin/env bash
# One-command setup: creates .venv/ at the repository root and installs aegis_gym with its test
# dependencies and the torch extra (GroundingDINO). Safe to rerun.
#   AEGIS_NO_TORCH=1 bash scripts/setup.sh   # skip torch/transformers (GroundingDINO tests then skip)
#   AEGIS_EXTRAS=test,torch,video,wandb bash scripts/setup.sh   # choose extras explicitly
#   AEGIS_NO_WARM=1 bash scripts/setup.sh   # skip compiling the numba kernels (scripts/warm_kernels.py)
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian packages: EGL/Mesa for headless MuJoCo rendering (MUJOCO_GL=egl), libusb for open3d, and a
# single-node Slurm (slurm-wlm, munge) for tests/test_slurm.py, which starts its own daemons.
debs=(libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri libglu1-mesa slurm-wlm munge)
missing=()
if command -v dpkg >/dev/null 2>&1; then
  for deb in "${debs[@]}"; do dpkg -s "$deb" >/dev/null 2>&1 || missing+=("$deb"); done
fi
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing Debian packages: ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
  else
    echo "warning: not root, so the Debian packages ${missing[*]} are not installed;" \
      "install them with: sudo apt-get install ${missing[*]} (without slurm-wlm/munge the Slurm test skips)" >&2
  fi
fi

python=${PYTHON:-python3.11}
command -v "$python" >/dev/null 2>&1 || python=python3
"$python" -c 'import sys; assert sys.version_info[:2] == (3, 11), f"aegis_gym needs Python 3.11, found {sys.version.split()[0]}"'
[ -x .venv/bin/python ] || "$python" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
extras=${AEGIS_EXTRAS:-test,torch}
if [ "${AEGIS_NO_TORCH:-0}" = 1 ]; then extras=test; fi
.venv/bin/python -m pip install -q -e ".[${extras}]"

# robosuite warns on every import until a private macro file exists; its own setup script copies the
# defaults (same values), interactively. Do the same copy here.
robosuite_dir=$(.venv/bin/python -c 'import importlib.util; print(importlib.util.find_spec("robosuite").submodule_search_locations[0])')
[ -f "$robosuite_dir/macros_private.py" ] || cp "$robosuite_dir/macros.py" "$robosuite_dir/macros_private.py"
# Compile the safety layer's numba kernels now (about a minute) rather than in the first run or test.
if [ "${AEGIS_NO_WARM:-0}" != 1 ]; then
  echo "compiling the safety layer's numba kernels (about a minute; AEGIS_NO_WARM=1 skips it)"
  MUJOCO_GL=${MUJOCO_GL:-egl} .venv/bin/python scripts/warm_kernels.py ||
    echo "warning: scripts/warm_kernels.py failed (see above); the first run compiles the kernels instead" >&2
fi
echo "aegis_gym installed in .venv (extras: ${extras}). Activate with: source .venv/bin/activate"
