#!/usr/bin/env bash
# Set up and pass the tests on a fresh machine (the README's test command; CI runs it).
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q torch==2.13.0
python -m pip install -q numpy scipy ninja pybind11 setuptools wheel pytest tqdm matplotlib
python -m pip install -q --no-build-isolation .
# Run from the tests folder so the installed package (with its compiled kernels) is imported.
cd tests && python -m pytest -q -x -p no:cacheprovider .
