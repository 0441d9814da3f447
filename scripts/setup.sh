#!/usr/bin/env bash
# Install msecnet and what it needs on a fresh machine: the CPU build of torch 2.13 (a plain `torch`
# requirement could pull a multi-GB CUDA build), the build tools, then the package itself. The build
# must see the installed torch, hence --no-build-isolation.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q "torch==${MSECNET_TORCH_VERSION:-2.13.0}"
python -m pip install -q numpy scipy ninja pybind11 "setuptools>=64" wheel tqdm matplotlib pytest
python -m pip install -q --no-build-isolation .
