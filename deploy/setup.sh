#!/usr/bin/env bash
# deploy/setup.sh — installs what mmrl needs to build and run, into the repository only.
#
# - Debian packages for headless EGL rendering (Mesa llvmpipe), only when missing.
# - .venv/ with pinned wheels: the lean libtorch (torch without its CUDA math wheels, which
#   is all tch needs on CPU), MuJoCo 3.17.0 (libmujoco.so) and dm-control 1.0.52 (--no-deps,
#   for its model files), and matplotlib with its dependencies for the learning-curve plot.
# - .venv/mmrl-libs/: stable links that .cargo/config.toml points cargo at
#   (libtorch, mujoco/libmujoco.so, dm_control).
#
# Idempotent: a stamp records what was installed; the second run takes well under a second.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

# Pinned wheels. Change a pin here and the next setup reinstalls.
WHEELS=(
  "torch==2.13.0"
  "nvidia-cuda-runtime==13.5.37"
  "nvidia-cuda-cupti==13.5.76"
  "mujoco==3.17.0"
  "dm-control==1.0.52"
  # plots/learning_curve.png (deploy/plot_run.py)
  "matplotlib==3.9.2" "numpy==2.1.3" "contourpy==1.3.1" "cycler==0.12.1" "fonttools==4.55.3"
  "kiwisolver==1.4.7" "packaging==24.2" "pillow==11.0.0" "pyparsing==3.2.0"
  "python-dateutil==2.9.0.post0" "six==1.16.0"
)
DEBS=(libegl1 libegl-mesa0 libgl1-mesa-dri libgles2)

venv="$root/.venv"
libs="$venv/mmrl-libs"
stamp="$libs/READY"
want="$(printf '%s\n' "${WHEELS[@]}" "${DEBS[@]}")"

links_ok() {
  [ -f "$libs/libtorch/lib/libtorch_cpu.so" ] && [ -f "$libs/mujoco/libmujoco.so" ] \
    && [ -f "$libs/dm_control/suite/cartpole.xml" ]
}

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && links_ok; then
  exit 0
fi

echo "mmrl setup: installing into $venv" >&2
start=$(date +%s)

# Debian packages (EGL + Mesa's software rasteriser for headless rendering).
missing=()
for p in "${DEBS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "mmrl setup: apt-get install ${missing[*]}" >&2
  sudo_cmd=""
  [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${missing[@]}"
fi

python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
# --no-deps: torch's CUDA math wheels (4 GB) are not needed to link tch; dm-control is
# only used for its model files here.
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps "${WHEELS[@]}"

site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
mkdir -p "$libs/mujoco"
ln -sfnr "$site/torch" "$libs/libtorch"
ln -sfnr "$site/dm_control" "$libs/dm_control"
mj="$(ls "$site"/mujoco/libmujoco.so.* | head -n 1)"
ln -sfnr "$mj" "$libs/mujoco/libmujoco.so"
ln -sfnr "$mj" "$libs/mujoco/$(basename "$mj")"

if ! links_ok; then
  echo "mmrl setup: FAILED: expected files missing under $libs" >&2
  exit 1
fi
printf '%s' "$want" > "$stamp"
echo "mmrl setup: done in $(( $(date +%s) - start )) s" >&2
