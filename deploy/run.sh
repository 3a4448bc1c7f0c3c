#!/usr/bin/env bash
# deploy/run.sh [CONFIG] [--actors N] [--set key=value ...] | --test — the main job.
#
# Runs setup if needed, builds the release binaries and starts the launcher `mmrl`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
deploy/setup.sh
cargo build --release --quiet --workspace --bins
if [ ! -x target/release/mmrl ] || ! target/release/mmrl --help >/dev/null 2>&1; then
  echo "deploy/run.sh: the launcher target/release/mmrl is missing or broken" >&2
  exit 1
fi
exec target/release/mmrl "$@"
