#!/usr/bin/env bash
# Set up .venv on a fresh machine: create it, install bathyslam with its test deps, the
# optional benchmark baselines and the vendor-format readers, and make sure open3d can load
# its system libraries (installing them with apt-get when we are root). The main job does not
# need open3d; its GICP back end and the tests do.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
stamp=.venv/.bathyslam-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -e '.[test,baselines,formats]'
  touch "$stamp"
fi
if ! .venv/bin/python -c "import open3d" >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "open3d cannot load its system libraries; installing them with apt-get"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      libusb-1.0-0 libgl1 libegl1 libx11-6 >/dev/null
  else
    echo "error: open3d needs libusb-1.0-0 libgl1 libegl1 libx11-6; install them (as root)" >&2
    exit 1
  fi
  .venv/bin/python -c "import open3d"
fi
# numba compiles the feature maps' kernels on first use and caches them beside their module:
# once here (about 6 s, then under 1 s), not in each worker of the first run
.venv/bin/python -c "import numpy as np; from bathyslam.pcss.features import compute_maps
cloud = np.random.default_rng(0).random((64, 3))
compute_maps(cloud, 10, 'surface_variation'), compute_maps(cloud, 10, 'quadric')"
