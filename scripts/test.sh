#!/usr/bin/env bash
# The test command (README and CI): set up if needed, then the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -q -m "not slow" tests "$@"
