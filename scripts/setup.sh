#!/usr/bin/env bash
# One-time, idempotent set-up: the package with its pinned stack, the dev tools, and the OpenLane-V2 devkit
# (the oracle of the metric exactness tests). Safe to rerun; pip skips what is installed. Fails if any step
# fails, the devkit included: without it those tests skip (fail under TOPOGPT_REQUIRE_DEVKIT=1, as in CI).
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q -e ".[dev]"
# The devkit pins an old stack; its pure-Python parts run beside ours, so install it without deps.
python -m pip install -q --no-deps -r requirements/devkit.txt
# ...and check that the tests can import it (tests/unit/metrics/devkit_oracle.py says why not).
python -c "import sys; sys.path.insert(0, 'tests/unit/metrics'); import devkit_oracle; sys.exit(devkit_oracle.load_devkit()[1])"
# The point-level metrics' compiled loops: built once here (about 30 s on 2 cores), then loaded from numba's cache.
python -c "from topogpt.metrics.functional.point_level import compile_kernels; compile_kernels()"
