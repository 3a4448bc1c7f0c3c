#!/usr/bin/env bash
# Soak benchmark (issue 9): a run of the real launcher (tiny test config, 2 actors) with a
# random fault every 30-60 s (SIGKILL/SIGSTOP of an actor, SIGKILL of the learner or the
# replay server, a torn replay or learner checkpoint followed by a kill). Reports faults
# injected and survived, recovery time p50/max per process kind, steps lost, the replay
# consistency check of the final checkpoint (`mmrl-replay --verify`) and leaked
# shared-memory files; last line `RESULT soak ...`. Exits non-zero unless every fault was
# survived, the replay is consistent, no file leaked and the launcher exited 0.
#
# Usage: deploy/bench.sh soak [--duration SECONDS (600)] [--min-gap 30] [--max-gap 60]
#        [--actors 2] [--seed N] [--profile debug|release] [--faults replay_kill,...]
# It builds (dev profile unless --profile release) the four binaries it drives.
set -euo pipefail
cd "$(dirname "$0")/../.."
profile=debug
for ((i = 1; i <= $#; i++)); do
  if [ "${!i}" = "--profile" ]; then j=$((i + 1)); profile="${!j}"; fi
done
if [ "$profile" = release ]; then
  cargo build --release -q -p mmrl-deploy -p mmrl-actor -p mmrl-learner -p mmrl-replay --bins
else
  cargo build -q -p mmrl-deploy -p mmrl-actor -p mmrl-learner -p mmrl-replay --bins
fi
python=python3
[ -x .venv/bin/python ] && python=.venv/bin/python
exec "$python" benchmarks/soak/soak.py "$@"
