#!/usr/bin/env bash
# One-time, idempotent set-up: the package with its pinned stack, the dev tools, and the optional
# OpenLane-V2 devkit (reference for the metric tests). Safe to rerun; pip skips what is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q -e ".[dev]"
if [ -f requirements/devkit.txt ]; then
  # The devkit pins an old stack; its pure-Python parts run beside ours, so install it without deps.
  python -m pip install -q --no-deps -r requirements/devkit.txt || echo "setup: devkit not installed (its tests will skip)" >&2
fi
