#!/usr/bin/env bash
# Runs the benchmarks of bench/ and prints their figures (see bench/README.md).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh" dev
cd "$ROOT"
for b in bench/bench_*.py; do echo "== $b"; python "$b" "$@"; done
