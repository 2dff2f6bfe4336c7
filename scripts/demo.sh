#!/usr/bin/env bash
# The main job on the built-in demo scene: set up .venv, generate the scene bag, replay it with and without
# integration (the paper's ablation), and print both metric tables side by side.
#
# Usage: bash scripts/demo.sh            (OUT=runs/demo ITERS=... to change where and how long)
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
OUT="${OUT:-runs/demo}"
ITERS="${ITERS:-300}"

echo "== set-up (.venv) =="
bash scripts/setup_env.sh
# shellcheck disable=SC1091
. .venv/bin/activate

echo "== generating the demo scene =="
opennerf make-scene "$OUT/scene.mcap" --seed 0 --frames 72 --size 200x150

# The default queries: each object's paraphrases (the scene's aliases, never seen by the simulated backend; their
# mean is the headline), its label (reported apart) and the parts' names and paraphrases.

echo "== replay with integration (Open-NeRF) =="
opennerf replay "$OUT/scene.mcap" --eval --iters "$ITERS" --out "$OUT/with_integration"
echo "== replay without integration (each view's own embeddings) =="
opennerf replay "$OUT/scene.mcap" --eval --iters "$ITERS" --no-integration \
  --out "$OUT/without_integration"

echo "== comparison =="
python -m ros2_opennerf.reporting "$OUT/with_integration/metrics.json" "$OUT/without_integration/metrics.json"
echo
echo "Relevancy heat maps and overlays: $OUT/*/images/   segmented clouds (PLY): $OUT/*/clouds/"
echo "Checkpoints: $OUT/*/checkpoint.safetensors   (opennerf query $OUT/with_integration/checkpoint.safetensors --query 'coffee cup')"
