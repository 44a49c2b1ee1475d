#!/usr/bin/env bash
# Creates .venv in the repository root and installs what is missing; a second run installs nothing.
# Usage: source scripts/setup.sh [runtime|dev]     (then .venv/bin is first on PATH)
#    or: bash scripts/setup.sh [runtime|dev]       (only installs)
# Python 3.11, 3.12 or 3.13 (python3.11 preferred, then 3.12, 3.13, then python3; PYTHON=... picks
# one). Versions come from constraints.txt (pip -c), so every install gets the same packages.
# Safe to source in an interactive shell: the work runs in a child bash with its own
# `set -euo pipefail`; on failure it returns non-zero and your shell is left as it was.

if [[ "${1:-}" == "--install" ]]; then
    # --- the child process: all the work, strict mode, `exit` ends only this process --------
    set -euo pipefail
    ROOT="$2"
    PROFILE="$3"
    VENV="$ROOT/.venv"
    CONSTRAINTS="$ROOT/constraints.txt"

    _apt_install() {
        # $1: the Debian package, $2: what needs it
        if [[ "$(id -u)" == "0" ]] && command -v apt-get >/dev/null; then
            echo "setup: installing Debian package $1 (needed for $2)" >&2
            if [[ ! -f "$VENV/.apt-updated" ]]; then apt-get update -qq >/dev/null; mkdir -p "$VENV"; touch "$VENV/.apt-updated"; fi
            DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$1" >/dev/null
        else
            echo "setup: $2 is missing. Install it first:  sudo apt-get install $1" >&2
            exit 1
        fi
    }

    _need_root_pkg() {
        # $1: a shared library or a command to look for, $2: the Debian package that provides it
        local probe="$1" pkg="$2"
        if [[ "$probe" == /* ]]; then [[ -e "$probe" ]] && return 0
        # (grep reads to the end: with -q it could close the pipe early and pipefail would say "missing")
        elif ldconfig -p 2>/dev/null | grep -F "$probe" >/dev/null; then return 0
        fi
        _apt_install "$pkg" "$probe"
    }

    _supported() {  # is $1 a Python 3.11, 3.12 or 3.13?
        "$1" -c 'import sys; sys.exit(not ((3, 11) <= sys.version_info[:2] <= (3, 13)))' 2>/dev/null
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

    if [[ -x "$VENV/bin/python" ]] && ! _supported "$VENV/bin/python"; then
        echo "setup: $VENV holds Python $("$VENV/bin/python" -c 'import platform; print(platform.python_version())'), not 3.11-3.13: remove it (rm -rf .venv) and run again" >&2
        exit 1
    fi
    if [[ ! -x "$VENV/bin/python" ]]; then
        py="${PYTHON:-}"
        if [[ -n "$py" ]] && ! _supported "$py"; then
            echo "setup: PYTHON=$py is not Python 3.11, 3.12 or 3.13" >&2
            exit 1
        fi
        if [[ -z "$py" ]]; then
            for cand in python3.11 python3.12 python3.13 python3; do
                if command -v "$cand" >/dev/null && _supported "$cand"; then py="$cand"; break; fi
            done
        fi
        if [[ -z "$py" ]]; then
            found="none"
            command -v python3 >/dev/null && found="python3 is $(python3 -c 'import platform; print(platform.python_version())')"
            echo "setup: Python 3.11, 3.12 or 3.13 is needed ($found); e.g. sudo apt-get install python3 python3-venv" >&2
            exit 1
        fi
        if ! "$py" -c 'import ensurepip, venv' 2>/dev/null; then  # Debian splits venv out
            ver="$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
            _apt_install "python$ver-venv" "$py -m venv"
        fi
        "$py" -m venv "$VENV"
    fi

    stamp="$VENV/.installed-$PROFILE"
    extra=""
    want="$(cat "$ROOT/pyproject.toml" "$CONSTRAINTS" 2>/dev/null | sha256sum | cut -d' ' -f1)"
    if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$want" ]]; then
        [[ "$PROFILE" == "dev" ]] && extra="[dev]"
        cflags=()
        [[ -f "$CONSTRAINTS" ]] && cflags=(-c "$CONSTRAINTS")
        # (pip's notes about index locations of this machine's configuration are filtered out)
        "$VENV/bin/python" -m pip install -q --disable-pip-version-check "${cflags[@]}" -e "$ROOT$extra" \
            2> >(grep -v -e "^WARNING: Location .* is ignored" -e "BuildBackendWarning" >&2)
        echo "$want" > "$stamp"
    fi
    exit 0
fi

# --- sourced (or run): install in a child bash, then put the venv on this shell's PATH ---------
_bonedrill_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if "${BASH:-bash}" "$_bonedrill_root/scripts/setup.sh" --install "$_bonedrill_root" "${1:-runtime}"; then
    export PATH="$_bonedrill_root/.venv/bin:$PATH"
    unset _bonedrill_root
else
    unset _bonedrill_root
    echo "setup: failed (see above); nothing was changed in this shell" >&2
    # sourced: hand the failure to the caller; run as a script: exit with it
    return 1 2>/dev/null || exit 1
fi
