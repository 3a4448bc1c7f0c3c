#!/usr/bin/env bash
# deploy/device-bundle.sh — packs what deploy/device-check.sh needs on the GPU test machine
# (no network, its own PyTorch 2.11.0, at most 64 MiB of files travel to it) into ONE
# compressed archive in a git-ignored folder that the device tool carries:
#
#   deploy/.device-bundle/mmrl-device.tar.xz   the archive (paths relative to the repo root)
#   deploy/.device-bundle/BUNDLE_INFO          what is in it (also inside the archive)
#
# Inside, laid out so that the binaries' run paths ($ORIGIN/../../.venv/mmrl-libs/...,
# .cargo/config.toml) resolve once it is unpacked in the repository root:
#   target/release/{mmrl,mmrl-actor,mmrl-replay,mmrl-learner,learner-bench,coral-bench}
#   target/release/examples/env_bench       debug info stripped (symbols kept for backtraces)
#   .venv/mmrl-libs/mujoco/libmujoco.so.3.17.0 (+ libmujoco.so)
#   .venv/mmrl-libs/dm_control/             only the model files the tasks read: suite/*.xml,
#                                           suite/common/, third_party/kinova/ (Jaco arm and
#                                           hand, decimated meshes), entities/props/duplo/
#   .venv/mmrl-device/py/                   merl_torch.py, coral_torch.py of this build
#   .venv/mmrl-device/glvnd/                libEGL.so.1 + libGLdispatch.so.0 (glvnd), used
#                                           there only where the machine has no libEGL.so.1
#   .venv/mmrl-device/mesa/                 Mesa's EGL + llvmpipe (lib/, dri/) and the libraries
#                                           they load, for the llvmpipe side of the render
#                                           comparison (the machine has no Mesa)
#   .venv/mmrl-device/BUNDLE_INFO
# `.venv/mmrl-libs/libtorch` (and `nvidia`) are not in it: device-check.sh links them to the
# machine's own torch. The binaries are built against this host's .venv torch, which must be
# the same version (2.11.0) as the machine's.
#
# The Mesa part does not change with the code, so it is compressed once and kept in
# target/device-bundle-cache/ (keyed by the Debian package versions); the archive is two
# xz streams one after the other (the code part, then Mesa): unpack with
# `tar --ignore-zeros -xJf` (device-check.sh does).
# libz3 and libicudata, which libLLVM and libxml2 load but llvmpipe never calls, are replaced
# by stubs (their soname, and ICU's one data symbol): 14 MB less compressed.
# DEVICE_BUNDLE_FULL_MESA=1 carries the real ones.
#
# Fails if the working tree that travels (`git ls-files -co --exclude-standard`) plus the
# bundle folder exceed DEVICE_BUNDLE_LIMIT_MIB (60; the device tool's hard limit is 64 MiB).
#
# Usage: deploy/device-bundle.sh [--no-build] [--force]
#   --no-build  use the binaries in target/release as they are (default: build them first
#               with `cargo build --release --workspace --bins --example env_bench`)
#   --force     repack even if the archive is newer than everything in it
# Prints the archive's size and the tree's; ends with `BUNDLE <path> bytes=... tree_bytes=...`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

build=1; force=0
for arg in "$@"; do
  case "$arg" in
    --no-build) build=0 ;;
    --force) force=1 ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "device-bundle: unknown argument $arg" >&2; exit 2 ;;
  esac
done

out_dir="deploy/.device-bundle"
archive="$out_dir/mmrl-device.tar.xz"
cache_dir="target/device-bundle-cache"
limit_mib="${DEVICE_BUNDLE_LIMIT_MIB:-60}"
libs=".venv/mmrl-libs"
bins=(mmrl mmrl-actor mmrl-replay mmrl-learner learner-bench coral-bench)
py=(benchmarks/learner/merl_torch.py benchmarks/coral/coral_torch.py)

say() { echo "device-bundle: $*" >&2; }
die() { echo "device-bundle: FAILED: $*" >&2; exit 1; }

deploy/setup.sh
if [ "$build" = 1 ]; then
  say "building release binaries (cargo build --release --workspace --bins --example env_bench)"
  cargo build --release --workspace --bins --example env_bench
fi
inputs=()
for b in "${bins[@]}"; do inputs+=("target/release/$b"); done
inputs+=(target/release/examples/env_bench "${py[@]}" deploy/device-bundle.sh)
for f in "${inputs[@]}"; do [ -f "$f" ] || die "$f missing (build first, or drop --no-build)"; done
mj="$(readlink -f "$libs/mujoco/libmujoco.so")"
[ -f "$mj" ] || die "libmujoco not found under $libs/mujoco (run deploy/setup.sh)"
dmc="$(readlink -f "$libs/dm_control")"
[ -f "$dmc/suite/cartpole.xml" ] || die "dm_control model files not found at $dmc"
torch_version="$(sed -n "s/^__version__ = '\(.*\)'/\1/p" "$libs/libtorch/version.py" 2>/dev/null || true)"

tree_bytes() {
  git ls-files -co --exclude-standard -z | xargs -0 -r stat -c %s -- 2>/dev/null | awk '{ s += $1 } END { print s + 0 }'
}
mib() { awk -v b="$1" 'BEGIN { printf "%.1f MiB", b / 1048576 }'; }
check_size() {
  local tree bundle total
  tree="$(tree_bytes)"; bundle="$(du -sb "$out_dir" | cut -f1)"; total=$((tree + bundle))
  echo "archive:      $archive $(stat -c %s "$archive") bytes ($(mib "$(stat -c %s "$archive")"))"
  echo "bundle folder: $out_dir $bundle bytes ($(mib "$bundle"))"
  echo "working tree that travels (git ls-files -co --exclude-standard): $tree bytes ($(mib "$tree"))"
  echo "together: $total bytes ($(mib "$total")); limit ${limit_mib} MiB (the device tool's hard limit: 64 MiB)"
  if [ "$total" -gt $((limit_mib * 1048576)) ]; then
    die "tree + bundle = $(mib "$total") > ${limit_mib} MiB: carry less, or ignore large untracked files"
  fi
  echo "BUNDLE $archive bytes=$(stat -c %s "$archive") tree_bytes=$tree total_bytes=$total limit_bytes=$((limit_mib * 1048576))"
}

# Up to date: newer than every input (the Mesa part has its own cache key, checked below).
mesa_key="$(dpkg-query -W -f '${Package}=${Version}\n' libegl-mesa0 libgl1-mesa-dri libglapi-mesa libgbm1 libglvnd0 libegl1 2>/dev/null | sort | tr '\n' ' ')full=${DEVICE_BUNDLE_FULL_MESA:-0} v3"
mesa_cache="$cache_dir/mesa-$(printf '%s' "$mesa_key" | sha256sum | cut -c1-16).tar.xz"
if [ "$force" = 0 ] && [ -f "$archive" ] && [ -f "$mesa_cache" ] && [ -f "$out_dir/BUNDLE_INFO" ]; then
  fresh=1
  for f in "${inputs[@]}" "$mj" "$mesa_cache"; do
    if [ "$f" -nt "$archive" ]; then fresh=0; break; fi
  done
  if [ "$fresh" = 1 ]; then
    say "archive up to date (newer than the binaries, libmujoco, the scripts and the Mesa part)"
    check_size
    exit 0
  fi
fi

stage="$(mktemp -d /tmp/mmrl-device-bundle.XXXXXX)"
trap 'rm -rf "$stage"' EXIT
mkdir -p "$out_dir" "$cache_dir"

# --- part 1: binaries, libmujoco, model files, the PyTorch scripts -------------------------
main="$stage/main"
mkdir -p "$main/target/release/examples" "$main/$libs/mujoco" "$main/$libs/dm_control" "$main/.venv/mmrl-device/py"
for b in "${bins[@]}"; do objcopy --strip-debug "target/release/$b" "$main/target/release/$b"; done
objcopy --strip-debug target/release/examples/env_bench "$main/target/release/examples/env_bench"
cp "$mj" "$main/$libs/mujoco/$(basename "$mj")"
ln -s "$(basename "$mj")" "$main/$libs/mujoco/libmujoco.so"
(
  cd "$dmc"
  find suite -maxdepth 1 -name '*.xml'
  find suite/common -maxdepth 1 -name '*.xml'
  find third_party/kinova -type f \( -name '*.xml' -o -name '*.stl' -o -name '*.png' -o -name '*.obj' \)
  find entities/props/duplo -type f ! -name '*.py' ! -path '*__pycache__*'
) | sort > "$stage/assets.txt"
(cd "$dmc" && tar -c -T "$stage/assets.txt") | tar -x -C "$main/$libs/dm_control"
for f in "${py[@]}"; do cp "$f" "$main/.venv/mmrl-device/py/"; done

# --- part 2: Mesa (EGL + llvmpipe) and glvnd, from this host's Debian packages --------------
if [ ! -f "$mesa_cache" ]; then
  say "packing Mesa from this host (once per package version; ~3 min on 2 cores)"
  m="$stage/mesa-root/.venv/mmrl-device"
  mkdir -p "$m/mesa/lib" "$m/mesa/dri" "$m/glvnd"
  sys=/usr/lib/x86_64-linux-gnu
  for f in "$sys/dri/swrast_dri.so" "$sys/libEGL_mesa.so.0" "$sys/libEGL.so.1" "$sys/libGLdispatch.so.0"; do
    [ -e "$f" ] || die "$f missing: install libegl-mesa0 libgl1-mesa-dri libegl1 (deploy/setup.sh does)"
  done
  cp -L "$sys/dri/swrast_dri.so" "$m/mesa/dri/swrast_dri.so"
  ln -s swrast_dri.so "$m/mesa/dri/kms_swrast_dri.so"
  cp -L "$sys/libEGL_mesa.so.0" "$m/mesa/lib/libEGL_mesa.so.0"
  cp -L "$sys/libEGL.so.1" "$m/glvnd/libEGL.so.1"
  cp -L "$sys/libGLdispatch.so.0" "$m/glvnd/libGLdispatch.so.0"
  # Everything they load but the C/C++ runtime, which the machine has (and must keep its own of).
  ldd "$sys/dri/swrast_dri.so" "$sys/libEGL_mesa.so.0" | awk '/=> \//{ print $1, $3 }' | sort -u |
    while read -r name path; do
      case "$name" in
        libc.so.*|libm.so.*|libpthread.so.*|libdl.so.*|librt.so.*|ld-linux*|libstdc++.so.*|libgcc_s.so.*) continue ;;
        libEGL.so.*|libGLdispatch.so.*) continue ;;
      esac
      if [ "${DEVICE_BUNDLE_FULL_MESA:-0}" != 1 ] && [[ "$name" == libz3.so.* ]]; then
        # libLLVM calls z3 only from its static analyser's constraint solver (unversioned
        # functions, nothing else); Mesa dlopens the driver with RTLD_NOW, so each must
        # exist: every Z3_* function libLLVM names, each one aborting if ever called.
        nm -D --undefined-only "$sys"/libLLVM*.so* 2>/dev/null | awk '$2 ~ /^Z3_/ { print $2 }' | sort -u |
          awk 'BEGIN { print "#include <stdlib.h>" } { printf "void %s(void) { abort(); }\n", $1 }' |
          gcc -shared -fPIC -x c - -o "$m/mesa/lib/$name" -Wl,-soname,"$name"
        echo "$name stub: $(nm -D --defined-only "$m/mesa/lib/$name" | grep -c ' T Z3_') aborting Z3_* functions (real: $path)" >> "$m/mesa/STUBS"
      elif [ "${DEVICE_BUNDLE_FULL_MESA:-0}" != 1 ] && [[ "$name" == libicudata.so.* ]]; then
        # libicuuc binds one data symbol of it at load time, icudt<major>_dat; ICU reads it
        # only to convert text, which Mesa never asks libxml2 for.
        major="${name#libicudata.so.}"; major="${major%%.*}"
        echo "const unsigned char icudt${major}_dat[64] __attribute__((aligned(16))) = {0};" |
          gcc -shared -fPIC -x c - -o "$m/mesa/lib/$name" -Wl,-soname,"$name"
        echo "$name stub: icudt${major}_dat only (real: $path)" >> "$m/mesa/STUBS"
      else
        cp -L "$path" "$m/mesa/lib/$name"
      fi
    done
  cp /usr/share/glvnd/egl_vendor.d/50_mesa.json "$m/mesa/50_mesa.json.in" 2>/dev/null ||
    printf '{\n    "file_format_version" : "1.0.0",\n    "ICD" : {\n        "library_path" : "libEGL_mesa.so.0"\n    }\n}\n' > "$m/mesa/50_mesa.json.in"
  printf '%s\n' "$mesa_key" > "$m/mesa/VERSION"
  (cd "$stage/mesa-root" && tar -c --owner=0 --group=0 --numeric-owner .venv) | xz -T2 -9 > "$mesa_cache.tmp"
  mv "$mesa_cache.tmp" "$mesa_cache"
  rm -rf "$stage/mesa-root"
fi

# --- BUNDLE_INFO, then the archive ---------------------------------------------------------
info="$main/.venv/mmrl-device/BUNDLE_INFO"
{
  echo "built=$(date -u +%Y-%m-%dT%H:%M:%SZ) host=$(hostname) os=$(. /etc/os-release && echo "$PRETTY_NAME")"
  echo "git=$(git rev-parse --short HEAD 2>/dev/null || echo none)$(git diff --quiet HEAD -- 2>/dev/null || echo +dirty)"
  echo "torch_built_against=${torch_version:-unknown} libtorch_device=$(cat "$libs/DEVICE" 2>/dev/null || echo '?')"
  echo "mujoco=$(basename "$mj")"
  echo "mesa=$mesa_key"
  echo "assets=$(wc -l < "$stage/assets.txt") files"
  (cd "$main" && find target .venv -type f ! -name 'BUNDLE_INFO*' -print0 | sort -z | xargs -0 sha256sum) | sed 's/^/sha256 /'
} > "$info.tmp"
mv "$info.tmp" "$info"
cp "$info" "$out_dir/BUNDLE_INFO"
say "compressing (xz -9)"
(cd "$main" && tar -c --owner=0 --group=0 --numeric-owner target .venv) | xz -T2 -9 > "$stage/main.tar.xz"
cat "$stage/main.tar.xz" "$mesa_cache" > "$archive.tmp"
mv "$archive.tmp" "$archive"
say "code part $(stat -c %s "$stage/main.tar.xz") bytes, Mesa part $(stat -c %s "$mesa_cache") bytes"
check_size
