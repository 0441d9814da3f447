#!/usr/bin/env bash
# Set up and run the main job: MSECNet normals (made consistent with --oriented) for the bundled cloud with the bundled
# weights, then a picture of them, in demo_output/ (replaced on each run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cloud=$(cd /tmp && python -c "import msecnet.assets as a; print(a.example_cloud())")
rm -rf demo_output && mkdir demo_output
msecnet predict "$cloud" -o demo_output/normals.ply --oriented
msecnet render demo_output/normals.ply -o demo_output/normals.png
echo "normals: $PWD/demo_output/normals.ply   picture: $PWD/demo_output/normals.png"
