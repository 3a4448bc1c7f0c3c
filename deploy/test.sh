#!/usr/bin/env bash
# deploy/test.sh — the whole test suite: setup (idempotent), then every workspace test.
#
# Prints nextest's per-test lines and its summary; exits non-zero on any failure.
# Extra arguments go to nextest (e.g. `deploy/test.sh -p mmrl-replay`).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
deploy/setup.sh
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --workspace --no-fail-fast "$@"
  # nextest does not run doctests.
  cargo test --workspace --doc --quiet
else
  cargo test --workspace --no-fail-fast "$@"
fi
