#!/usr/bin/env bash
# Lint (ruff check, ruff format --check, mypy) then the whole test suite. Extra arguments go to pytest.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh" dev
cd "$ROOT"
ruff check .
ruff format --check .
mypy
pytest "$@"
