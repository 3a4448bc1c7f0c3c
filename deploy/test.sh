#!/usr/bin/env bash
# deploy/test.sh — the whole test suite: setup (idempotent), the hygiene gates (`cargo fmt
# --check`, `cargo clippy --all-targets -D warnings`, with `missing_docs` and
# `undocumented_unsafe_blocks` on), every workspace test (their
# build also builds the process binaries the multi-process tests start: each binary crate
# has an integration test), the comparison suite's Python tests (benchmarks/compare), then
# the single-host test mode of a real run (`deploy/run.sh --test`).
#
# Prints nextest's per-test lines and summary, then the test run's PASS/FAIL lines; exits
# non-zero on any failure. Extra arguments go to nextest (e.g. `deploy/test.sh -p mmrl-replay`).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
deploy/setup.sh
if [ "$#" -eq 0 ]; then
  # Hygiene first (seconds when warm): the tree is formatted and lint-clean, or CI fails.
  cargo fmt --all --check
  cargo clippy --workspace --all-targets --quiet -- -D warnings
fi
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --workspace --no-fail-fast "$@"
  # nextest does not run doctests.
  cargo test --workspace --doc --quiet
else
  cargo test --workspace --no-fail-fast "$@"
fi
if [ "$#" -eq 0 ]; then
  # The comparison suite's statistics and runner, and the live-metrics exporter (Python,
  # the project venv).
  .venv/bin/python -m unittest discover -s benchmarks/compare -p 'test_*.py'
  .venv/bin/python -m unittest discover -s deploy -p 'test_*.py'
  deploy/run.sh --test --set run.dir=\"target/test-runs\"
fi
