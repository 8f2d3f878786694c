#!/usr/bin/env bash
# The project's test command (README): everything CI checks, runnable by hand.
# fmt, clippy and rustdoc with warnings as errors, then every test of the
# workspace in release mode (rapier and candle are far too slow unoptimised).
set -euo pipefail
cd "$(dirname "$0")/.."

export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}"

step() { printf '\n==> %s\n' "$*"; }

step "rustfmt"
cargo fmt --all -- --check

step "clippy"
cargo clippy --release --workspace --all-targets -- -D warnings

step "rustdoc (warnings are errors: broken links, missing docs)"
RUSTDOCFLAGS="-D warnings" cargo doc --release --no-deps --workspace

step "chromium (for the viewer's browser test)"
# cli/tests/viewer.rs drives headless Chromium and fails without it: install
# Debian's package where it is missing (CI is a fresh Debian with root or sudo).
if command -v chromium >/dev/null 2>&1; then
    echo "found $(command -v chromium)"
else
    sudo=""
    if [[ "$(id -u)" != 0 ]]; then sudo="sudo"; fi
    $sudo apt-get update -qq
    # (fonts-dejavu-core: the page's text in the screenshot)
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        chromium fonts-dejavu-core
fi

step "tests"
cargo test --release --workspace

step "python client (client-py)"
# A virtual environment at $1 unless one is there.
make_venv() {
    local py="${PYTHON:-python3}" dir=$1
    if [[ ! -x "$dir/bin/python" ]]; then
        # Debian's python3 may lack ensurepip (python3-venv): fall back to virtualenv.
        "$py" -m venv "$dir" 2>/dev/null || {
            rm -rf "$dir"
            # (PIP_BREAK_SYSTEM_PACKAGES: a --user install on a PEP 668 system)
            PIP_BREAK_SYSTEM_PACKAGES=1 "$py" -m pip install --quiet --user virtualenv
            "$py" -m virtualenv --quiet "$dir"
        }
    fi
}
# Every Python install goes through uv (pinned, bootstrapped with pip into
# the client's venv): it unpacks each wheel once into a cache inside the
# checkout (.uv-cache, git-ignored, about 6.5 GB with the trainers) and
# hardlinks the venvs' files to it, so the three venvs that carry torch
# (client, RLlib, BenchMARL) hold one copy of it instead of three, plus a
# pip cache: a CI run once died of a full disk installing the second one.
# Venvs that pip filled before keep their own copies (remove
# client-py/.venv* once to share). UV_CACHE_DIR and UV_LINK_MODE may be set
# by the caller; a pip index set in PIP_INDEX_URL is uv's too.
UV_VERSION=0.13.15
export UV_CACHE_DIR="${UV_CACHE_DIR:-$PWD/.uv-cache}"
export UV_LINK_MODE="${UV_LINK_MODE:-hardlink}"
if [[ -n "${PIP_INDEX_URL:-}" ]]; then
    export UV_DEFAULT_INDEX="${UV_DEFAULT_INDEX:-$PIP_INDEX_URL}"
fi
# usage: venv_install VENV PIP-ARGS...
venv_install() {
    local venv=$1
    shift
    local uv=client-py/.venv/bin/uv have=""
    if [[ -x "$uv" ]]; then have="$("$uv" --version 2>/dev/null || true)"; fi
    if [[ "$have" != "uv $UV_VERSION"* ]]; then
        make_venv client-py/.venv
        client-py/.venv/bin/python -m pip install --quiet --disable-pip-version-check "uv==$UV_VERSION"
    fi
    "$uv" pip install --quiet --python "$venv/bin/python" "$@"
}
# True unless CODIMAD_SKIP_TRAINERS=1 (which both trainers' stages honour).
trainers_wanted() {
    if [[ "${CODIMAD_SKIP_TRAINERS:-0}" == 1 ]]; then
        echo "skipped (CODIMAD_SKIP_TRAINERS=1)"
        return 1
    fi
}
trainers_stage() {
    # The Python trainers' adapters (codimad.sb3, codimad.torchrl) need torch,
    # stable-baselines3 and torchrl: about 5.7 GB, half a minute to install
    # from PyPI here. Set CODIMAD_SKIP_TRAINERS=1 to leave them out; their tests are
    # then reported as skipped.
    step "python trainers (torch, stable-baselines3, torchrl)"
    trainers_wanted || return 0
    local start=$SECONDS
    venv_install "$1" -e 'client-py[test,trainers]'
    echo "installed in $((SECONDS - start)) s"
}
own_venv_stage() {
    # A trainer whose pins clash with the trainers stage's gets a venv of its
    # own (torch again, hardlinked from uv's cache), the extra NAME installed into
    # client-py/.venv-NAME, and its test file run there against the server.
    # Skipped with CODIMAD_SKIP_TRAINERS=1.
    # usage: own_venv_stage TITLE NAME TESTS URL ZENOH BIN [VAR=VALUE...]
    local title=$1 name=$2 tests=$3 url=$4 zenoh=$5 bin=$6
    shift 6
    step "python trainers: $title (own venv)"
    trainers_wanted || return 0
    local venv=client-py/.venv-$name start=$SECONDS
    make_venv "$venv"
    venv_install "$venv" -e "client-py[test,$name]"
    echo "installed in $((SECONDS - start)) s"
    (cd client-py && env CODIMAD_URL="$url" CODIMAD_ZENOH="$zenoh" CODIMAD_BIN="$bin" "$@" \
        ".venv-$name/bin/python" -m pytest -q "$tests")
}
trainers_own_venvs() {
    # RLlib pins its own Gymnasium (ray 2.61: gymnasium==1.2.2); its tests
    # start a local Ray cluster on 127.0.0.1.
    own_venv_stage "RLlib on a local Ray cluster" rllib tests/test_rllib.py "$@"
    # BenchMARL 1.5.2 pins torchrl>=0.10,<0.12 (the trainers stage has 0.15);
    # its tests run MAPPO and IPPO on every task for a few hundred env-steps.
    # One torch thread: two on these two cores fight the server (15x slower).
    own_venv_stage "BenchMARL task family" benchmarl tests/test_benchmarl.py "$@" OMP_NUM_THREADS=1
}
python_stage() {
    # Set CODIMAD_SKIP_PYTHON=1 to run the Rust checks only.
    if [[ "${CODIMAD_SKIP_PYTHON:-0}" == 1 ]]; then
        echo "skipped (CODIMAD_SKIP_PYTHON=1)"
        return
    fi
    # The server binary as the tests stage built it: the same command, so
    # nothing is compiled again (a plain `cargo build -p codimad` resolves
    # the dependencies' features without the dev-dependencies' and rebuilt
    # zenoh and candle a second time: 3 min 45 s and its own copy on disk).
    # So the Python tests run the binary with the features the workspace's
    # tests unify, which may be a superset of what `cargo build` gives.
    cargo test --release --workspace --no-run
    local venv=client-py/.venv
    make_venv "$venv"
    venv_install "$venv" -e 'client-py[test]'
    trainers_stage "$venv"
    "$venv/bin/ruff" check client-py
    "$venv/bin/ruff" format --check client-py
    (cd client-py && .venv/bin/mypy)

    # CODIMAD_BIN: test this server binary instead of the one just built.
    local bin
    bin="$(realpath "${CODIMAD_BIN:-target/release/codimad}")"
    local port zport
    # Two free loopback ports, HTTP and zenoh (both sockets held while
    # picking, so the two differ).
    read -r port zport < <("$venv/bin/python" -c 'import socket; s, t = socket.socket(), socket.socket(); s.bind(("127.0.0.1", 0)); t.bind(("127.0.0.1", 0)); print(s.getsockname()[1], t.getsockname()[1])')
    local url="http://127.0.0.1:$port" zenoh="tcp/127.0.0.1:$zport" log
    log="$(mktemp)"
    "$bin" serve --http "127.0.0.1:$port" --zenoh "$zenoh" 2>"$log" &
    local server=$!
    # Always stop the server, whatever pytest does.
    # shellcheck disable=SC2064 # expand now: the locals are gone at exit
    trap "kill $server 2>/dev/null; wait $server 2>/dev/null; rm -f '$log'" EXIT
    if "$venv/bin/python" - "$url" <<'PY'
import sys, time, urllib.request
for _ in range(200):
    try:
        urllib.request.urlopen(sys.argv[1] + "/healthz", timeout=1)
        sys.exit(0)
    except OSError:
        time.sleep(0.05)
sys.exit("codimad serve did not come up")
PY
    then :; else cat "$log" >&2; return 1; fi
    # (the zenoh transport waits for the server's zenoh route by itself)
    (cd client-py && CODIMAD_URL="$url" CODIMAD_ZENOH="$zenoh" CODIMAD_BIN="$bin" \
        .venv/bin/python -m pytest -q)
    trainers_own_venvs "$url" "$zenoh" "$bin"
    kill "$server"
    wait "$server" 2>/dev/null || true
    trap - EXIT
    rm -f "$log"

    step "OpenAPI document against the server (schemathesis)"
    # Its own venv, so that its pins never change the client's test tools.
    # Pinned: a newer schemathesis may add checks (scripts/schemathesis.toml).
    local stv=client-py/.venv-schemathesis
    make_venv "$stv"
    venv_install "$stv" 'schemathesis==4.32.5'
    CODIMAD_BIN="$bin" scripts/schemathesis.sh "$stv"
}
python_stage

step "all checks passed"
