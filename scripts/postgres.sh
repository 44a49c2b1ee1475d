#!/usr/bin/env bash
# A throwaway PostgreSQL cluster on 127.0.0.1 for the tests (Debian's postgresql package).
#
#   scripts/postgres.sh start [DIR]   initdb into DIR (default: a new temp dir), start it on a
#                                     free 127.0.0.1 port, create the database "bonedrill" and
#                                     print its SQLAlchemy URL (postgresql+psycopg://...) as the
#                                     last line of stdout (also written to DIR/url)
#   scripts/postgres.sh stop DIR      stop that cluster and remove DIR
#   scripts/postgres.sh available     exit 0 when the server binaries are installed
#   scripts/postgres.sh install       apt-get install postgresql when missing (needs root)
#
# initdb refuses to run as root, so as root the cluster belongs to the "postgres" user that the
# Debian package creates. The cluster trades durability for speed (fsync off): test data only.
# Example:  export BONEDRILL_TEST_DATABASE_URL=$(scripts/postgres.sh start /tmp/pg | tail -n 1)
set -euo pipefail

find_bindir() {
    if [ -n "${PG_BINDIR:-}" ] && [ -x "$PG_BINDIR/initdb" ]; then
        echo "$PG_BINDIR"
        return 0
    fi
    local d
    d=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
    if [ -n "$d" ] && [ -x "$d/initdb" ] && [ -x "$d/pg_ctl" ]; then
        echo "$d"
        return 0
    fi
    if command -v initdb >/dev/null 2>&1 && command -v pg_ctl >/dev/null 2>&1; then
        dirname "$(command -v initdb)"
        return 0
    fi
    return 1
}

as_owner() {
    # Run a command as the cluster's owner: "postgres" when we are root, else ourselves.
    if [ "$(id -u)" = 0 ]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

free_port() {
    local py
    py=$(command -v python3 || command -v python)
    "$py" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()'
}

cmd=${1:-}
case "$cmd" in
available)
    find_bindir >/dev/null
    ;;
install)
    if find_bindir >/dev/null; then
        exit 0
    fi
    if [ "$(id -u)" != 0 ]; then
        echo "postgres.sh: installing postgresql needs root (apt-get install postgresql)" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends postgresql >/dev/null
    find_bindir >/dev/null
    ;;
start)
    bindir=$(find_bindir) || {
        echo "postgres.sh: no PostgreSQL server binaries (apt-get install postgresql)" >&2
        exit 2
    }
    dir=${2:-$(mktemp -d -t bonedrill-pg.XXXXXX)}
    mkdir -p "$dir"
    dir=$(cd "$dir" && pwd)
    if [ -e "$dir/data" ]; then
        echo "postgres.sh: $dir/data exists already; stop that cluster first" >&2
        exit 1
    fi
    mkdir -p "$dir/sock"
    password=$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')
    printf '%s\n' "$password" >"$dir/pwfile"
    chmod 600 "$dir/pwfile"
    if [ "$(id -u)" = 0 ]; then
        id postgres >/dev/null 2>&1 || {
            echo "postgres.sh: running as root needs the 'postgres' user (Debian package)" >&2
            exit 1
        }
        chown -R postgres:postgres "$dir"
        # the owner must reach the directory through its parents (mktemp makes them 0700)
        parent=$(dirname "$dir")
        while [ "$parent" != "/" ]; do
            chmod o+x "$parent" 2>/dev/null || true
            parent=$(dirname "$parent")
        done
    fi
    as_owner "$bindir/initdb" -D "$dir/data" -U postgres --pwfile="$dir/pwfile" \
        --auth=scram-sha-256 --encoding=UTF8 --locale=C.UTF-8 >"$dir/initdb.log" 2>&1 || {
        cat "$dir/initdb.log" >&2
        exit 1
    }
    started=0
    for _ in 1 2 3 4 5; do
        port=$(free_port)
        if as_owner "$bindir/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
            -o "-c listen_addresses=127.0.0.1 -p $port -k $dir/sock -c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=50" \
            start >/dev/null; then
            started=1
            break
        fi
    done
    if [ "$started" != 1 ]; then
        tail -n 20 "$dir/server.log" >&2 || true
        exit 1
    fi
    PGPASSWORD=$password "$bindir/createdb" -h 127.0.0.1 -p "$port" -U postgres bonedrill
    url="postgresql+psycopg://postgres:$password@127.0.0.1:$port/bonedrill"
    printf '%s\n' "$url" >"$dir/url"
    printf '%s\n' "$port" >"$dir/port"
    echo "$url"
    ;;
stop)
    dir=${2:?usage: postgres.sh stop DIR}
    if [ -d "$dir/data" ]; then
        bindir=$(find_bindir) || exit 0
        as_owner "$bindir/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null 2>&1 || true
    fi
    rm -rf "$dir"
    ;;
*)
    sed -n '2,14p' "$0" >&2
    exit 64
    ;;
esac
