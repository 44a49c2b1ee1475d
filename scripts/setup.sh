#!/usr/bin/env bash
# Creates .venv in the repository root and installs what is missing; a second run installs nothing.
# Usage: source scripts/setup.sh [runtime|dev]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PROFILE="${1:-runtime}"
VENV="$ROOT/.venv"

_need_root_pkg() {
    # $1: a shared library or a command to look for, $2: the Debian package that provides it
    local probe="$1" pkg="$2"
    if [[ "$probe" == /* ]]; then [[ -e "$probe" ]] && return 0
    # (grep reads to the end: with -q it could close the pipe early and pipefail would say "missing")
    elif ldconfig -p 2>/dev/null | grep -F "$probe" >/dev/null; then return 0
    fi
    if [[ "$(id -u)" == "0" ]] && command -v apt-get >/dev/null; then
        echo "setup: installing Debian package $pkg (needed for $probe)" >&2
        if [[ ! -f "$VENV/.apt-updated" ]]; then apt-get update -qq >/dev/null; mkdir -p "$VENV"; touch "$VENV/.apt-updated"; fi
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$pkg" >/dev/null
    else
        echo "setup: $probe is missing. Install it first:  sudo apt-get install $pkg" >&2
        exit 1
    fi
}

# open3d (also open3d-cpu) links libusb-1.0 at import time.
_need_root_pkg "libusb-1.0.so.0" "libusb-1.0-0"
if [[ "$PROFILE" == "dev" ]]; then
    # The browser tests drive Debian's chromium through Playwright; never a downloaded browser.
    _need_root_pkg "/usr/bin/chromium" "chromium"
    # The persistence tests also run on a throwaway PostgreSQL (tests/app/test_postgres.py).
    if ! bash "$ROOT/scripts/postgres.sh" available >/dev/null 2>&1; then
        if [[ "$(id -u)" == "0" ]]; then
            bash "$ROOT/scripts/postgres.sh" install >&2 || echo "setup: PostgreSQL could not be installed; its tests will skip" >&2
        else
            echo "setup: PostgreSQL not found; its tests will skip (sudo apt-get install postgresql)" >&2
        fi
    fi
fi

PY="${PYTHON:-}"
if [[ -z "$PY" ]]; then
    for cand in python3.11 python3; do
        if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY="$cand"; break; fi
    done
fi
if [[ -z "$PY" ]]; then echo "setup: Python 3.11 is needed (python3.11 not found)" >&2; exit 1; fi
if [[ ! -x "$VENV/bin/python" ]]; then "$PY" -m venv "$VENV"; fi

STAMP="$VENV/.installed-$PROFILE"
WANT="$(cat "$ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [[ ! -f "$STAMP" || "$(cat "$STAMP")" != "$WANT" ]]; then
    EXTRA=""; [[ "$PROFILE" == "dev" ]] && EXTRA="[dev]"
    # (pip's notes about index locations of this machine's configuration are filtered out)
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e "$ROOT$EXTRA" \
        2> >(grep -v -e "^WARNING: Location .* is ignored" -e "BuildBackendWarning" >&2)
    echo "$WANT" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
