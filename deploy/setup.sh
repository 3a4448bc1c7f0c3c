#!/usr/bin/env bash
# deploy/setup.sh — installs what mmrl needs to build and run, into the repository only.
#
# - Debian packages for headless EGL rendering (Mesa llvmpipe; the NVIDIA driver's own EGL
#   is used where it is installed), only when missing.
# - .venv/ with pinned wheels: torch 2.11.0 (the version tch 0.24 binds, and the GPU test
#   machine's), MuJoCo 3.17.0 (libmujoco.so) and dm-control 1.0.52 (--no-deps, for its model
#   files), and matplotlib/numpy/scipy for the plots and the statistics of the benchmarks.
#   Which torch libraries: MMRL_DEVICE=cpu|cuda|auto (default auto: cuda where `nvidia-smi`
#   answers). cpu: the lean libtorch (torch without its CUDA math wheels; all tch needs on
#   a CPU, ≈1.3 GB). cuda: torch with every CUDA wheel libtorch_cuda.so loads (cuBLAS,
#   cuDNN, NCCL, cuSPARSE(Lt), cuFFT, cuRAND, cuSOLVER, NVRTC, nvJitLink, cuFile, NVSHMEM;
#   ≈5 GB more). A CPU host never downloads the CUDA wheels.
# - .venv/mmrl-libs/: stable links that .cargo/config.toml points cargo at
#   (libtorch, mujoco/libmujoco.so, dm_control) and DEVICE, the torch build installed
#   ("cpu" or "cuda"), which the binaries' build scripts read to link libtorch_cuda
#   (shared/link_torch_cuda.rs).
#
# Idempotent: a stamp records what was installed; the second run takes well under a second.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

# Pinned wheels. Change a pin here and the next setup reinstalls.
WHEELS=(
  "mujoco==3.17.0"
  "dm-control==1.0.52"
  # plots (deploy/plot_run.py) and the comparison statistics (benchmarks/compare)
  "matplotlib==3.9.2" "numpy==2.1.3" "contourpy==1.3.1" "cycler==0.12.1" "fonttools==4.55.3"
  "kiwisolver==1.4.7" "packaging==24.2" "pillow==11.0.0" "pyparsing==3.2.0"
  "python-dateutil==2.9.0.post0" "six==1.16.0" "scipy==1.14.1"
  # live metrics: deploy/tb_export.py writes TensorBoard event files with tensorboardX;
  # `.venv/bin/tensorboard --logdir runs` shows them, tbparse reads them (pandas)
  "tensorboardX==2.6.5" "protobuf==7.37.0" "tensorboard==2.21.0" "tensorboard-data-server==0.7.2"
  "grpcio==1.86.1" "absl-py==2.5.1" "Markdown==3.11.4" "MarkupSafe==3.0.4" "Werkzeug==3.1.9"
  "tbparse==0.0.9" "pandas==3.1.2" "typing_extensions==4.16.0"
)
TORCH_VERSION="2.11.0"
# The lean libtorch: what libtorch_cpu.so and libc10.so load.
TORCH_CPU=("torch==$TORCH_VERSION" "nvidia-cuda-runtime==13.0.96" "nvidia-cuda-cupti==13.0.85")
# What libtorch_cuda.so loads besides (torch 2.11.0's own pins: cuda-toolkit 13.0.2's parts).
TORCH_CUDA_EXTRA=(
  "nvidia-cublas==13.1.0.3" "nvidia-cuda-nvrtc==13.0.88" "nvidia-cufft==12.0.0.61"
  "nvidia-cufile==1.15.1.6" "nvidia-curand==10.4.0.35" "nvidia-cusolver==12.0.4.66"
  "nvidia-cusparse==12.6.3.3" "nvidia-nvjitlink==13.0.88" "nvidia-nvtx==13.0.85"
  "nvidia-cudnn-cu13==9.19.0.56" "nvidia-cusparselt-cu13==0.8.0" "nvidia-nccl-cu13==2.28.9"
  "nvidia-nvshmem-cu13==3.4.5"
)
device="${MMRL_DEVICE:-auto}"
case "$device" in
  auto)
    if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
      device=cuda
    else
      device=cpu
    fi ;;
  cpu|cuda) ;;
  *) echo "mmrl setup: MMRL_DEVICE must be cpu, cuda or auto, not '$device'" >&2; exit 2 ;;
esac
if [ "$device" = cuda ]; then
  TORCH_WHEELS=("${TORCH_CPU[@]}" "${TORCH_CUDA_EXTRA[@]}")
else
  TORCH_WHEELS=("${TORCH_CPU[@]}")
fi
# iproute2, iptables, openssl: the cross-host tests make network namespaces and veth links,
# drop packets at random on a host's link (iptables' `statistic` match; this machine's
# kernel has no `netem` qdisc) and make a run's TLS certificates (deploy/make-certs.sh).
DEBS=(libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 iproute2 iptables openssl)

venv="$root/.venv"
libs="$venv/mmrl-libs"
stamp="$libs/READY"
# `deploy/setup.sh --print-wheels`: the pinned wheels this host (or MMRL_DEVICE) gets, one
# per line, without installing anything.
if [ "${1:-}" = "--print-wheels" ]; then
  echo "device=$device"
  printf '%s\n' "${TORCH_WHEELS[@]}" "${WHEELS[@]}"
  exit 0
fi
want="$(printf '%s\n' "device=$device" "${TORCH_WHEELS[@]}" "${WHEELS[@]}" "${DEBS[@]}")"

links_ok() {
  [ -f "$libs/libtorch/lib/libtorch_cpu.so" ] && [ -f "$libs/mujoco/libmujoco.so" ] \
    && [ -f "$libs/dm_control/suite/cartpole.xml" ] && [ "$(cat "$libs/DEVICE" 2>/dev/null)" = "$device" ]
}

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && links_ok; then
  exit 0
fi

echo "mmrl setup: installing into $venv (torch $TORCH_VERSION, $device)" >&2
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
# --no-deps everywhere: every wheel is pinned above; torch's Python-side dependencies
# (sympy, triton, ...) are not needed to link tch; dm-control is used for its model files.
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps \
  "${TORCH_WHEELS[@]}" "${WHEELS[@]}"
if [ "$device" = cpu ]; then
  # A host that switched from cuda to cpu: drop the CUDA math wheels again (≈5 GB).
  extra_names=()
  for w in "${TORCH_CUDA_EXTRA[@]}"; do extra_names+=("${w%%==*}"); done
  "$venv/bin/pip" uninstall --quiet --yes "${extra_names[@]}" >/dev/null 2>&1 || true
fi
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
mkdir -p "$libs/mujoco"
ln -sfnr "$site/torch" "$libs/libtorch"
ln -sfnr "$site/dm_control" "$libs/dm_control"
mj="$(ls "$site"/mujoco/libmujoco.so.* | head -n 1)"
ln -sfnr "$mj" "$libs/mujoco/libmujoco.so"
ln -sfnr "$mj" "$libs/mujoco/$(basename "$mj")"

# The nvidia/ wheels beside torch/: libtorch's run paths ($ORIGIN/../../nvidia/...) find
# them through this link too.
[ -d "$site/nvidia" ] && ln -sfnr "$site/nvidia" "$libs/nvidia"
printf '%s' "$device" > "$libs/DEVICE"

if ! links_ok; then
  echo "mmrl setup: FAILED: expected files missing under $libs" >&2
  exit 1
fi
printf '%s' "$want" > "$stamp"
echo "mmrl setup: done in $(( $(date +%s) - start )) s" >&2
