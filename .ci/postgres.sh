#!/usr/bin/env bash
# A throwaway PostgreSQL server on loopback for the tests that need one (tests/loop/test_campaign_postgres.py).
#
#   .ci/postgres.sh up      install the Debian package `postgresql` when it is missing (as root: apt-get), create a
#                           cluster in $GRIPFORGE_TEST_PGDIR (default: a new /tmp/gripforge-pg.XXXXXX), start it on
#                           127.0.0.1 (a free port, no other address), create a role and a database with a random
#                           password, and print the `export ...` lines the tests read (eval them):
#                             GRIPFORGE_TEST_POSTGRES_URL       postgresql://gripforge@127.0.0.1:PORT/gripforge_test
#                             GRIPFORGE_TEST_POSTGRES_PASSWORD  the role's password (not in the URL)
#                             GRIPFORGE_TEST_POSTGRES_CTL       this script (the tests stop and start the server)
#                             GRIPFORGE_TEST_PGDIR              the cluster's folder
#   .ci/postgres.sh stop    stop that server (pg_ctl -m fast)
#   .ci/postgres.sh start   start it again (same port, same data)
#   .ci/postgres.sh down    stop it and remove its folder
#
# Works as root (the server runs as the package's `postgres` user) and as an ordinary user with the package
# installed; leaves the package's own cluster alone. Progress goes to stderr, the exports to stdout.
set -euo pipefail

say() { echo "postgres.sh: $*" >&2; }

bindir() {
    local d
    d=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
    if [[ -z "$d" || ! -x "$d/initdb" ]]; then
        return 1
    fi
    echo "$d"
}

install_server() {
    if bindir >/dev/null; then
        return 0
    fi
    if [[ $(id -u) -ne 0 ]]; then
        say "PostgreSQL is not installed and this is not root: apt-get install postgresql first"
        exit 1
    fi
    say "installing the Debian package postgresql"
    # Keep the package's own cluster from being started by the install (restored right after).
    local policy=/usr/sbin/policy-rc.d made=0
    if [[ ! -e $policy ]]; then
        printf '#!/bin/sh\nexit 101\n' >"$policy" && chmod +x "$policy" && made=1
    fi
    DEBIAN_FRONTEND=noninteractive apt-get update -q >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2 || { [[ $made -eq 1 ]] && rm -f "$policy"; exit 1; }
    [[ $made -eq 1 ]] && rm -f "$policy"
    bindir >/dev/null
}

# Run a server program as the cluster's owner (`postgres` when we are root).
as_owner() {
    if [[ $(id -u) -eq 0 ]]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

pgdir() {
    if [[ -z "${GRIPFORGE_TEST_PGDIR:-}" ]]; then
        say "GRIPFORGE_TEST_PGDIR is not set (eval the output of '$0 up' first)"
        exit 1
    fi
    echo "$GRIPFORGE_TEST_PGDIR"
}

free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

cmd_up() {
    install_server
    local bin dir port password
    bin=$(bindir)
    dir=${GRIPFORGE_TEST_PGDIR:-$(mktemp -d /tmp/gripforge-pg.XXXXXX)}
    mkdir -p "$dir"
    if [[ $(id -u) -eq 0 ]]; then
        chown postgres:postgres "$dir"
    fi
    chmod 700 "$dir"
    port=$(free_port)
    password=$(head -c 24 /dev/urandom | base64 | tr -dc 'A-Za-z0-9' | head -c 24)
    as_owner "$bin/initdb" -D "$dir/data" -U postgres --auth-local=trust --auth-host=scram-sha-256 \
        --encoding=UTF8 --no-instructions >"$dir/initdb.log" 2>&1 || { cat "$dir/initdb.log" >&2; exit 1; }
    # Loopback only; the socket in the cluster's own folder; no durability needed for a test server.
    as_owner tee -a "$dir/data/postgresql.conf" >/dev/null <<EOF
listen_addresses = '127.0.0.1'
port = $port
unix_socket_directories = '$dir'
fsync = off
synchronous_commit = off
full_page_writes = off
max_connections = 100
EOF
    as_owner "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 start >&2
    as_owner "$bin/psql" -h "$dir" -p "$port" -U postgres -d postgres -v ON_ERROR_STOP=1 -q >&2 <<EOF
CREATE ROLE gripforge LOGIN PASSWORD '$password';
CREATE DATABASE gripforge_test OWNER gripforge;
EOF
    say "server up on 127.0.0.1:$port (folder $dir)"
    echo "export GRIPFORGE_TEST_PGDIR='$dir'"
    echo "export GRIPFORGE_TEST_POSTGRES_URL='postgresql://gripforge@127.0.0.1:$port/gripforge_test'"
    echo "export GRIPFORGE_TEST_POSTGRES_PASSWORD='$password'"
    echo "export GRIPFORGE_TEST_POSTGRES_CTL='$(cd "$(dirname "$0")" && pwd)/$(basename "$0")'"
}

cmd_stop() {
    local dir
    dir=$(pgdir)
    as_owner "$(bindir)/pg_ctl" -D "$dir/data" -m fast -w -t 60 stop >&2
}

cmd_start() {
    local dir
    dir=$(pgdir)
    as_owner "$(bindir)/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 start >&2
}

cmd_down() {
    local dir
    dir=${GRIPFORGE_TEST_PGDIR:-}
    if [[ -z "$dir" || ! -d "$dir" ]]; then
        return 0
    fi
    if [[ -f "$dir/data/postmaster.pid" ]]; then
        as_owner "$(bindir)/pg_ctl" -D "$dir/data" -m fast -w -t 60 stop >&2 || true
    fi
    rm -rf "$dir"
    say "server stopped, $dir removed"
}

case "${1:-}" in
    up) cmd_up ;;
    stop) cmd_stop ;;
    start) cmd_start ;;
    down) cmd_down ;;
    *) say "usage: $0 up|stop|start|down"; exit 2 ;;
esac
