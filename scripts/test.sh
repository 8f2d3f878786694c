#!/usr/bin/env bash
# The project's test command (README): everything CI checks, runnable by hand.
# fmt, clippy with -D warnings, then every test of the workspace in release
# mode (rapier and candle are far too slow unoptimised).
set -euo pipefail
cd "$(dirname "$0")/.."

export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}"

step() { printf '\n==> %s\n' "$*"; }

step "rustfmt"
cargo fmt --all -- --check

step "clippy"
cargo clippy --release --workspace --all-targets -- -D warnings

step "tests"
cargo test --release --workspace

step "all checks passed"
