#!/usr/bin/env bash
# Runs bonedrill with the demo phantom loaded. Extra arguments go to `bonedrill`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh" runtime
cd "$ROOT"
exec bonedrill "$@"
