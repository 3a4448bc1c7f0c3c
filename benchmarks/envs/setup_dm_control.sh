#!/usr/bin/env bash
# Installs dm_control's own Python environment for the envs benchmark into
# benchmarks/.venv-envs (idempotent): dm-control 1.0.52 with MuJoCo 4.0.1 (its minimum),
# PyOpenGL for EGL rendering.
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=benchmarks/.venv-envs
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import dm_control.suite" 2>/dev/null; then
  exit 0
fi
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q dm-control==1.0.52 mujoco==4.0.1 numpy scipy lxml absl-py dm-env dm-tree \
  pyopengl pyparsing glfw labmaze protobuf requests tqdm setuptools
