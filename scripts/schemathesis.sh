#!/usr/bin/env bash
# Property-based test of the OpenAPI document against the server:
# schemathesis (all checks, 40 examples per operation) against a server
# without a token and one with a token, both on 127.0.0.1. Zero failures
# means the served document says exactly what the server does.
#
#   scripts/schemathesis.sh [VENV]   # VENV: a venv with schemathesis (default client-py/.venv-schemathesis)
#
# Needs target/release/codimad. The servers are stopped (by PID) on exit.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${1:-client-py/.venv-schemathesis}"
bin="${CODIMAD_BIN:-target/release/codimad}"
st="$venv/bin/schemathesis"
[[ -x "$st" ]] || { echo "schemathesis is not installed in $venv" >&2; exit 1; }
[[ -x "$bin" ]] || { echo "$bin is not built" >&2; exit 1; }

pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

# Two free loopback ports, both sockets held while picking (so they differ).
read -r open_port locked_port < <("$venv/bin/python" -c 'import socket; s, t = socket.socket(), socket.socket(); s.bind(("127.0.0.1", 0)); t.bind(("127.0.0.1", 0)); print(s.getsockname()[1], t.getsockname()[1])')

# Small limits: fuzzed creates stay cheap (the served document states them).
limits=(--max-envs 8 --max-sessions 16)
token="schemathesis-$RANDOM"
"$bin" serve --http "127.0.0.1:$open_port" "${limits[@]}" >/dev/null 2>&1 &
pids+=($!)
"$bin" serve --http "127.0.0.1:$locked_port" --token "$token" "${limits[@]}" >/dev/null 2>&1 &
pids+=($!)

# Waits for the server on port $1, then checks that GET /v1/info without a
# token answers $2 (200 open, 401 locked): the right server is on the port.
wait_up() {
    "$venv/bin/python" - "$1" "$2" <<'PY'
import sys, time, urllib.error, urllib.request
port, want = sys.argv[1], int(sys.argv[2])
for _ in range(200):
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1)
        break
    except OSError:
        time.sleep(0.05)
else:
    sys.exit(f"server on port {port} did not start")
try:
    got = urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/info", timeout=5).status
except urllib.error.HTTPError as e:
    got = e.code
if got != want:
    sys.exit(f"port {port}: GET /v1/info answered {got}, expected {want}")
PY
}
wait_up "$open_port" 200
wait_up "$locked_port" 401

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
