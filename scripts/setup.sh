#!/usr/bin/env bash
# Makes the project's Python environment: .venv at the repository root with scripts/requirements.txt
# (numpy, pillow, shapely, pyogrio, pyproj, pytest, rerun-sdk; pinned). Run once; then
#   .venv/bin/python scripts/navsim_export.py ...     or   source .venv/bin/activate
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --disable-pip-version-check -r scripts/requirements.txt
echo "ready: .venv (activate with: source .venv/bin/activate)"
