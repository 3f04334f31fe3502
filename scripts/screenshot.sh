#!/usr/bin/env bash
# Regenerates docs/demo.png and docs/compare.png: recordings in the real Rerun viewer, headless
# (software Vulkan). Needs: apt-get install mesa-vulkan-drivers libvulkan1; pip install rerun-sdk==0.36.3
set -euo pipefail
cd "$(dirname "$0")/.."
cargo run --release -- demo --force --out recordings/demo.rrd
rerun --headless --bind 127.0.0.1 --port 9878 --screenshot-to docs/demo.png --window-size 1600x1000 recordings/demo.rrd
cargo run --release -- compare --force --out recordings/compare.rrd
rerun --headless --bind 127.0.0.1 --port 9878 --screenshot-to docs/compare.png --window-size 1600x1000 recordings/compare.rrd
test -s docs/demo.png && test -s docs/compare.png
