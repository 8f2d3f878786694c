#!/usr/bin/env bash
# Property-based test of the OpenAPI document against the server:
# schemathesis (all checks, 40 examples per operation) against a server
# without a token and one with a token, both on 127.0.0.1. Zero failures
# means the served document says exactly what the server does.
#
#   scripts/schemathesis.sh [VENV]   # VENV: a venv with schemathesis (default client-py/.venv)
#
# Needs target/release/codimad. The servers are stopped (by PID) on exit.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${1:-client-py/.venv}"
bin="${CODIMAD_BIN:-target/release/codimad}"
st="$venv/bin/schemathesis"
[[ -x "$st" ]] || { echo "schemathesis is not installed in $venv" >&2; exit 1; }
[[ -x "$bin" ]] || { echo "$bin is not built" >&2; exit 1; }

pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

free_port() { "$venv/bin/python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

# Small limits: fuzzed creates stay cheap (the served document states them).
limits=(--max-envs 8 --max-sessions 16)
token="schemathesis-$RANDOM"
open_port=$(free_port)
"$bin" serve --http "127.0.0.1:$open_port" "${limits[@]}" >/dev/null 2>&1 &
pids+=($!)
locked_port=$(free_port)
"$bin" serve --http "127.0.0.1:$locked_port" --token "$token" "${limits[@]}" >/dev/null 2>&1 &
pids+=($!)

wait_up() {
    for _ in $(seq 100); do
        "$venv/bin/python" -c "import urllib.request, sys; urllib.request.urlopen('http://127.0.0.1:$1/healthz')" 2>/dev/null && return 0
        sleep 0.1
    done
    echo "server on port $1 did not start" >&2
    return 1
}
wait_up "$open_port"
wait_up "$locked_port"

run() { # label url [extra args]
    local label=$1 url=$2
    shift 2
    echo "== schemathesis: $label"
    "$st" --config-file scripts/schemathesis.toml --no-color run "$url/v1/openapi.json" \
        --checks all --max-examples 40 --seed 1 --generation-database none "$@"
}
status=0
run "server without a token" "http://127.0.0.1:$open_port" || status=1
run "server with a token" "http://127.0.0.1:$locked_port" -H "Authorization: Bearer $token" || status=1
exit "$status"
