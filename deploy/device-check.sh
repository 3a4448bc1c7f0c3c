#!/usr/bin/env bash
# deploy/device-check.sh — the GPU check of issue #14 (items 7 and 8), run ON the project's
# GPU test machine (16 cores, one H100/H200, no network, its own PyTorch 2.11.0 in
# python3) from the repository root, in one device-tool call (docs/gpu.md):
#
#   run(command="bash deploy/device-check.sh", carry=["deploy/.device-bundle"], timeout_s=540)
#
# The bundle (deploy/device-bundle.sh, built on a development host) holds the stripped
# release binaries, libmujoco, the model files, Mesa and the PyTorch scripts; this script
#   0. unpacks it into place and links .venv/mmrl-libs/libtorch (and nvidia/) to the
#      machine's own torch, so the binaries' run paths resolve;
#   1. compares versions: the machine's torch must be 2.11.0, the one the binaries were
#      built against; `mmrl-learner probe` must report cuda_available=true (else: ldd);
#   2. times the MERL update at the paper config (batch 256, 84x84x9, 1024x6 MLPs) on
#      cuda:0, tch (learner-bench) against PyTorch (benchmarks/learner/merl_torch.py) on
#      the same GPU, and V-CoRAL's full update at the paper's sizes (32 x 32 sub-sequences;
#      coral-bench against benchmarks/coral/coral_torch.py, parameter counts checked equal);
#      ratio = PyTorch ms / tch ms (>= 1: tch no slower);
#   3. Jaco reach-duplo env steps/s at 84x84 (physics + render + proprio, env_bench --quick),
#      NVIDIA EGL against Mesa llvmpipe (the bundle's) on the same machine, 1 process and 14
#      processes side by side (summed, measured over the same window);
#   4. a 4-minute run of deploy/configs/merl-reach-duplo.toml (paper sizes) with 14 actors
#      through the launcher: env frames/s, updates/s, the learner's batch-wait share, GPU
#      utilisation and memory (nvidia-smi every 3 s), policy lag; frames/s against DrQ-v2's
#      96 frames/s on one V100 (facebookresearch/drqv2#10) at DrQ-v2's update-to-data ratio,
#      one update (batch 256) per 4 env frames: action repeat 1 here,
#      learner.run.updates_per_step = 0.25.
# Everything within DEVICE_CHECK_BUDGET_S (480) seconds of wall time, each step under its own
# timeout; a step that fails prints why, its figures are `na`, and the next step runs. Then
# a table and one line
#   RESULT device torch=… gpu=… merl_tch_ms=… merl_torch_ms=… merl_ratio=… coral_ratio=…
#     jaco_egl_1=… jaco_llvmpipe_1=… jaco_egl_14=… jaco_llvmpipe_14=… frames_per_s=…
#     updates_per_s=… batch_wait_share=… gpu_util_mean=… policy_lag=… vs_drqv2=…
# What it prints goes to $OUT/device-check.txt and its raw logs to $OUT/logs.tar.xz when OUT
# is set (the device tool brings $OUT back), else under runs/device-check/.
#
# `deploy/device-check.sh --dry-run [--no-build]` runs the CPU parts here (under 2 minutes once
# the binaries are built): builds (or reuses) the bundle and checks its size, unpacks it into
# a temporary folder and runs the unpacked binaries from there against this host's
# .venv/mmrl-libs/libtorch: probe, a small CPU MERL and CoRAL update benchmark (PyTorch side
# too where a torch can be imported), a few seconds of Jaco stepping on the bundle's Mesa
# llvmpipe (1 and 2 processes), a 20-second launcher run of deploy/configs/test.toml; the
# same table with `na` for the GPU-only figures and `RESULT device-dry-run ...`.
#
# Env: DEVICE_CHECK_BUDGET_S (480), DEVICE_CHECK_RUN_S (240: the launcher run), DEVICE_CHECK_ACTORS
# (14), DEVICE_CHECK_THREADS (4: libtorch threads of both update benchmarks),
# DEVICE_CHECK_PYTHON (python3: the machine's PyTorch), DEVICE_CHECK_DRY_PYTHON (the dry run's
# PyTorch: none by default, so that side is `na` there; the scripts are still byte-compiled),
# DEVICE_CHECK_NO_STOP=1 (go on after a CUDA probe that failed: tests this script off-GPU).
set -uo pipefail
export RUST_BACKTRACE=0  # errors print their cause chain; a backtrace would push it out of the tail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

dry=0; bundle_args=()
for arg in "$@"; do
  case "$arg" in
    --dry-run) dry=1 ;;
    --no-build) bundle_args+=(--no-build) ;;
    -h|--help) sed -n '2,/^set -uo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "device-check: unknown argument $arg (--dry-run, --no-build)" >&2; exit 2 ;;
  esac
done

if [ "$dry" = 0 ] && [ -z "${OUT:-}" ] && [ "${DEVICE_CHECK_HERE:-0}" != 1 ]; then
  # The real check unpacks the bundle over target/release and .venv/mmrl-libs: only on the
  # GPU test machine's copy of the tree (the device tool sets OUT there).
  echo "device-check: this runs on the GPU test machine through the device tool (docs/gpu.md); here, run it with --dry-run (DEVICE_CHECK_HERE=1 forces it, unpacking over this checkout)" >&2
  exit 2
fi
if [ -n "${OUT:-}" ]; then outdir="$OUT"
elif [ "$dry" = 1 ]; then outdir="runs/device-check/dry-run"
else outdir="runs/device-check"; fi
mkdir -p "$outdir"
outdir="$(cd "$outdir" && pwd)"
work="$(mktemp -d /tmp/mmrl-device-check.XXXXXX)"
logs="$work/logs"
mkdir -p "$logs"

t0=$(date +%s)
budget="${DEVICE_CHECK_BUDGET_S:-480}"
threads="${DEVICE_CHECK_THREADS:-4}"
archive="deploy/.device-bundle/mmrl-device.tar.xz"
task="jaco/reach-duplo"
drqv2_fps=96

declare -A R
for k in torch gpu merl_tch_ms merl_torch_ms merl_ratio coral_tch_ms coral_torch_ms coral_ratio \
         jaco_egl_1 jaco_llvmpipe_1 jaco_egl_14 jaco_llvmpipe_14 jaco_llvmpipe_2 frames_per_s \
         updates_per_s batch_wait_share gpu_util_mean gpu_mem_max_mib policy_lag policy_lag_max \
         vs_drqv2 utd_measured learner_device built_torch; do R[$k]=na; done

elapsed() { echo $(( $(date +%s) - t0 )); }
left() { echo $(( budget - $(elapsed) )); }
step() { echo; echo "== [$(elapsed) s] $*"; }
note() { echo "   $*"; }
# value of key $1 (key=value, space separated) in file $2
kv() { grep -o "\b$1=[^ ]*" "$2" 2>/dev/null | head -1 | cut -d= -f2; }
ratio() { awk -v a="$1" -v b="$2" 'BEGIN { if (a == "na" || b == "na" || b + 0 == 0) print "na"; else printf "%.3f", a / b }'; }
# runs "$@" under a timeout of $1 s, output to $logs/$2; prints its last lines on failure
timed() {
  local limit="$1" name="$2"; shift 2
  timeout -k 10 "$limit" "$@" > "$logs/$name" 2>&1
  local rc=$?
  if [ "$rc" != 0 ]; then
    note "FAILED ($name: exit $rc$([ "$rc" = 124 ] && echo ", timed out after ${limit} s")); last lines:"
    tail -n 12 "$logs/$name" | sed 's/^/     | /'
  fi
  return "$rc"
}
has_lib() { # a library the dynamic loader finds without our help
  ldconfig -p 2>/dev/null | grep -qE "^[[:space:]]+$1 " && return 0
  local d
  for d in ${LD_LIBRARY_PATH//:/ }; do [ -e "$d/$1" ] && return 0; done
  return 1
}

main() {
  local rc=0
  steps || rc=$?
  table
  return "$rc"
}

steps() {
  echo "device-check $([ "$dry" = 1 ] && echo "--dry-run ")started $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(uname -n) ($(nproc) cores), budget ${budget} s"
  echo "output: $outdir/device-check.txt, raw logs: $outdir/logs.tar.xz"

  # ---- 0. the bundle ----------------------------------------------------------------------
  if [ "$dry" = 1 ]; then
    step "0. bundle: deploy/device-bundle.sh ${bundle_args[*]:-}"
    if ! timed 1500 bundle.log deploy/device-bundle.sh "${bundle_args[@]}"; then
      echo "device-check: the bundle could not be built or is too large (see above)"; return 1
    fi
    grep -E "^(archive|bundle folder|working tree[^:]*|together):" "$logs/bundle.log" | sed 's/^/   /'
    t0=$(date +%s)  # the dry run's 2 minutes start after the (cached) bundle
  fi
  step "0. unpack $archive"
  if [ ! -f "$archive" ]; then
    echo "device-check: $archive not found: build it on a development host with deploy/device-bundle.sh and name deploy/.device-bundle in the device tool's carry list"
    return 1
  fi
  local dest
  if [ "$dry" = 1 ]; then dest="$work/unpacked"; mkdir -p "$dest"; else dest="$root"; fi
  # Two xz streams one after the other (device-bundle.sh): --ignore-zeros reads past the
  # first tar's end. Without an xz program, Python's lzma reads both streams.
  if command -v xz > /dev/null 2>&1; then
    timed 120 unpack.log tar --ignore-zeros -xJf "$archive" -C "$dest" || return 1
  else
    note "no xz program here: decompressing with python3's lzma"
    timed 120 unpack.log bash -c 'python3 -c "import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), sys.stdout.buffer)" "$1" | tar --ignore-zeros -x -C "$2"' _ "$archive" "$dest" || return 1
  fi
  note "unpacked $(du -sh "$archive" | cut -f1) into $dest ($(du -sh "$dest/target" "$dest/.venv/mmrl-device" 2>/dev/null | awk '{ printf "%s %s  ", $1, $2 }'))"
  local info="$dest/.venv/mmrl-device/BUNDLE_INFO"
  grep -vE "^sha256 " "$info" | sed 's/^/   bundle: /'
  R[built_torch]="$(sed -n 's/.*torch_built_against=\([^ ]*\).*/\1/p' "$info")"

  local py="${DEVICE_CHECK_PYTHON:-python3}" torch_dir="" nvidia_dir=""
  if [ "$dry" = 1 ]; then
    torch_dir="$(readlink -f "$root/.venv/mmrl-libs/libtorch")"
    [ -e "$root/.venv/mmrl-libs/nvidia" ] && nvidia_dir="$(readlink -f "$root/.venv/mmrl-libs/nvidia")"
  else
    torch_dir="$("$py" -c 'import torch, os; print(os.path.dirname(torch.__file__))' 2> "$logs/torch-import.log")"
    if [ -z "$torch_dir" ]; then
      echo "device-check: $py cannot import torch:"; tail -5 "$logs/torch-import.log"; return 1
    fi
    [ -d "$(dirname "$torch_dir")/nvidia" ] && nvidia_dir="$(dirname "$torch_dir")/nvidia"
  fi
  rm -rf "$dest/.venv/mmrl-libs/libtorch" "$dest/.venv/mmrl-libs/nvidia"
  ln -s "$torch_dir" "$dest/.venv/mmrl-libs/libtorch"
  [ -n "$nvidia_dir" ] && ln -s "$nvidia_dir" "$dest/.venv/mmrl-libs/nvidia"
  note ".venv/mmrl-libs/libtorch -> $torch_dir"
  [ -n "$nvidia_dir" ] && note ".venv/mmrl-libs/nvidia -> $nvidia_dir"
  B="$dest/target/release"
  export MMRL_ASSETS_DIR="$dest/.venv/mmrl-libs/dm_control"
  note "MMRL_ASSETS_DIR=$MMRL_ASSETS_DIR"
  local b bad=0
  for b in mmrl mmrl-actor mmrl-replay mmrl-learner learner-bench coral-bench examples/env_bench; do
    if ldd "$B/$b" 2>&1 | grep -q "not found"; then
      note "$b: libraries not found:"; ldd "$B/$b" | grep "not found" | sed 's/^/     | /'; bad=1
    fi
  done
  ldd "$B/mmrl-actor" > "$logs/ldd-mmrl-actor.txt" 2>&1
  note "mmrl-actor loads $(grep -oE '(libtorch_cpu|libc10|libmujoco)[^ ]* => [^ ]*' "$logs/ldd-mmrl-actor.txt" | sed 's/ => / from /' | tr '\n' ';' | sed 's/;/; /g')"
  if ! grep -q "$dest/target/release/../../.venv/mmrl-libs/mujoco/" "$logs/ldd-mmrl-actor.txt" ||
     ! grep -q "$dest/target/release/../../.venv/mmrl-libs/libtorch/" "$logs/ldd-mmrl-actor.txt"; then
    note "FAILED: libmujoco or libtorch does not resolve inside the unpacked bundle (the run paths)"; bad=1
  fi
  [ "$bad" = 1 ] && { echo "device-check: the unpacked binaries do not resolve their libraries"; return 1; }

  # ---- 1. versions, CUDA ------------------------------------------------------------------
  step "1. versions"
  local machine_torch
  if [ "$dry" = 1 ]; then
    machine_torch="$(sed -n "s/^__version__ = '\(.*\)'/\1/p" "$torch_dir/version.py")"
  else
    machine_torch="$("$py" -c 'import torch; print(torch.__version__)' 2>/dev/null)"
    "$py" -c 'import torch, sys; print("   python", sys.version.split()[0], "torch", torch.__version__, "cuda", torch.version.cuda, "cudnn", torch.backends.cudnn.version(), "available", torch.cuda.is_available())' 2>&1
  fi
  R[torch]="${machine_torch:-na}"
  note "torch: this machine ${machine_torch:-?} (${torch_dir}), the binaries were built against ${R[built_torch]}"
  note "os: $(. /etc/os-release 2>/dev/null && echo "$PRETTY_NAME"), $(ldd --version 2>&1 | head -1)"
  if [ "${machine_torch%%+*}" != "2.11.0" ] || [ "${R[built_torch]%%+*}" != "2.11.0" ]; then
    echo "device-check: STOP: torch version mismatch: this machine has ${machine_torch:-none}, the bundle's binaries were built against ${R[built_torch]}; both must be 2.11.0 (tch 0.24 binds 2.11.0; deploy/setup.sh pins it)"
    return 1
  fi
  pre=""
  if [ "$dry" = 0 ] && [ -f "$torch_dir/lib/libtorch_cuda.so" ]; then
    # Built on a CPU host, the binaries leave libtorch_cuda out (rustc's --as-needed drops
    # it, shared/build_torch_cuda.rs); loading it first registers libtorch's CUDA backend.
    pre="$dest/.venv/mmrl-libs/libtorch/lib/libtorch_cuda.so"
    note "LD_PRELOAD=$pre for the binaries that use libtorch (the bundle's were linked without libtorch_cuda)"
  fi
  if command -v nvidia-smi > /dev/null 2>&1; then
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | sed 's/^/   gpu: /'
  fi
  timeout 60 env ${pre:+LD_PRELOAD="$pre"} "$B/mmrl-learner" probe > "$logs/probe.txt" 2>&1
  sed 's/^/   probe: /' "$logs/probe.txt"
  R[gpu]="$(sed -n 's/^device\.0=//p' "$logs/probe.txt" | tr ' ' '_')"; R[gpu]="${R[gpu]:-na}"
  if [ "$dry" = 0 ] && ! grep -q "^cuda_available=true" "$logs/probe.txt" && [ "${DEVICE_CHECK_NO_STOP:-0}" = 1 ]; then
    note "probe: no CUDA; going on (DEVICE_CHECK_NO_STOP=1: a test of this script off the GPU machine)"
  elif [ "$dry" = 0 ] && ! grep -q "^cuda_available=true" "$logs/probe.txt"; then
    echo "device-check: STOP: mmrl-learner probe does not report cuda_available=true. ldd of the learner (LD_PRELOAD=$pre):"
    env ${pre:+LD_PRELOAD="$pre"} ldd "$B/mmrl-learner" 2>&1 | sed 's/^/   | /'
    nvidia-smi -L 2>&1 | sed 's/^/   nvidia-smi: /'
    ls /usr/local/nvidia/lib64 2>&1 | head -20 | sed 's/^/   \/usr\/local\/nvidia\/lib64: /'
    return 1
  fi

  # EGL: the machine's NVIDIA driver, glvnd's libEGL (the bundle's where the machine lacks
  # one), and the bundle's Mesa for llvmpipe.
  local gl_ld="" d
  for d in /usr/local/nvidia/lib64 /usr/local/nvidia/lib; do [ -d "$d" ] && gl_ld="${gl_ld:+$gl_ld:}$d"; done
  if [ "$dry" = 0 ] && has_lib libEGL.so.1; then note "libEGL.so.1 (glvnd): the machine's"
  else
    gl_ld="$dest/.venv/mmrl-device/glvnd${gl_ld:+:$gl_ld}"
    note "libEGL.so.1 (glvnd): the bundle's ($([ "$dry" = 1 ] && echo "dry run: proves it" || echo "the machine has none"))"
  fi
  local mesa="$dest/.venv/mmrl-device/mesa"
  sed "s|\"libEGL_mesa.so.0\"|\"$mesa/lib/libEGL_mesa.so.0\"|" "$mesa/50_mesa.json.in" > "$work/50_mesa.json"
  nv_env=(LD_LIBRARY_PATH="${gl_ld}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}")
  mesa_env=(LD_LIBRARY_PATH="$mesa/lib${gl_ld:+:$gl_ld}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
            __EGL_VENDOR_LIBRARY_FILENAMES="$work/50_mesa.json" LIBGL_DRIVERS_PATH="$mesa/dri" LP_NUM_THREADS=0)
  note "Mesa: the bundle's ($(cat "$mesa/VERSION" 2>/dev/null | cut -c1-60)...; stubs: $(cut -d' ' -f1 "$mesa/STUBS" 2>/dev/null | tr '\n' ' '))"

  # ---- 2. update benchmarks -------------------------------------------------------------
  local dev="cuda:0" merl_args coral_args torch_py
  merl_args=(--threads "$threads" --paper-repeats 30 --paper-only)
  coral_args=(--threads "$threads" --sizes paper --variants v --paper-repeats 10)
  torch_py="$py"
  if [ "$dry" = 1 ]; then
    dev="cpu"
    merl_args=(--threads 2 --paper-repeats 3 --paper-batch 16 --paper-only)
    coral_args=(--threads 2 --sizes cpu --variants v --cpu-repeats 3)
    torch_py="$(dry_python)"
    if python3 -m py_compile "$dest/.venv/mmrl-device/py/merl_torch.py" "$dest/.venv/mmrl-device/py/coral_torch.py" 2> "$logs/py_compile.log"; then
      note "merl_torch.py and coral_torch.py (the bundle's) compile"
    else
      note "FAILED: the bundle's PyTorch scripts do not compile:"; sed 's/^/     | /' "$logs/py_compile.log"
    fi
  fi
  step "2a. MERL update, paper networks, batch $([ "$dry" = 1 ] && echo "16 (dry run; CPU)" || echo 256), $dev: tch vs PyTorch"
  if timed 120 merl-tch.log env ${pre:+LD_PRELOAD="$pre"} "$B/learner-bench" --device "$dev" "${merl_args[@]}"; then
    R[merl_tch_ms]="$(kv paper_update_ms "$logs/merl-tch.log")"; R[merl_tch_ms]="${R[merl_tch_ms]:-na}"
    sed 's/^/   tch:     /' "$logs/merl-tch.log" | grep -v "^   tch:     *$"
  fi
  if [ -z "$torch_py" ]; then
    note "PyTorch side skipped: no python with an importable torch here (DEVICE_CHECK_DRY_PYTHON names one)"
  elif timed 120 merl-torch.log env PYTHONUNBUFFERED=1 "$torch_py" -W ignore "$dest/.venv/mmrl-device/py/merl_torch.py" --device "$dev" "${merl_args[@]}"; then
    R[merl_torch_ms]="$(kv paper_update_ms "$logs/merl-torch.log")"; R[merl_torch_ms]="${R[merl_torch_ms]:-na}"
    sed 's/^/   pytorch: /' "$logs/merl-torch.log"
  fi
  R[merl_ratio]="$(ratio "${R[merl_torch_ms]}" "${R[merl_tch_ms]}")"
  note "MERL: tch ${R[merl_tch_ms]} ms, PyTorch ${R[merl_torch_ms]} ms, PyTorch/tch ${R[merl_ratio]}"

  local case=paper_v; [ "$dry" = 1 ] && case=cpu_v
  step "2b. V-CoRAL full update, $([ "$dry" = 1 ] && echo "CPU preset (16 x 16; dry run)" || echo "paper sizes (32 x 32)"), $dev: tch vs PyTorch"
  if timed 30 coral-dump.log "$B/coral-bench" "${coral_args[@]}" --dump-configs "$work/coral.json"; then
    if timed 150 coral-tch.log env ${pre:+LD_PRELOAD="$pre"} "$B/coral-bench" "${coral_args[@]}" --device "$dev"; then
      R[coral_tch_ms]="$(kv "${case}_update_ms" "$logs/coral-tch.log")"; R[coral_tch_ms]="${R[coral_tch_ms]:-na}"
      grep -v "_params=" "$logs/coral-tch.log" | sed 's/^/   tch:     /'
    fi
    if [ -z "$torch_py" ]; then
      note "PyTorch side skipped: no python with an importable torch here"
    elif timed 150 coral-torch.log env PYTHONUNBUFFERED=1 "$torch_py" -W ignore \
         "$dest/.venv/mmrl-device/py/coral_torch.py" --threads "${coral_args[1]}" --device "$dev" --configs "$work/coral.json"; then
      grep -v "_params=" "$logs/coral-torch.log" | sed 's/^/   pytorch: /'
      local tp pp
      tp="$(kv "${case}_params" "$logs/coral-tch.log")"; pp="$(kv "${case}_params" "$logs/coral-torch.log")"
      if [ -n "$tp" ] && [ "$tp" != "$pp" ]; then
        note "FAILED: parameter counts differ (the two sides do not build the same networks):"
        note "  tch:     $tp"
        note "  pytorch: $pp"
      else
        R[coral_torch_ms]="$(kv "${case}_update_ms" "$logs/coral-torch.log")"; R[coral_torch_ms]="${R[coral_torch_ms]:-na}"
        [ -n "$tp" ] && note "parameter counts equal ($(kv "${case}_params_total" "$logs/coral-tch.log"))"
      fi
    fi
  fi
  R[coral_ratio]="$(ratio "${R[coral_torch_ms]}" "${R[coral_tch_ms]}")"
  note "V-CoRAL: tch ${R[coral_tch_ms]} ms, PyTorch ${R[coral_torch_ms]} ms, PyTorch/tch ${R[coral_ratio]}"

  # ---- 3. Jaco env steps/s, NVIDIA EGL against llvmpipe -----------------------------------
  local many=14 secs=5; [ "$dry" = 1 ] && { many=2; secs=3; }
  step "3. $task 84x84 env steps/s (physics + render + proprio), ${secs} s windows, 1 and $many processes"
  if [ "$dry" = 1 ]; then
    note "NVIDIA EGL: skipped (dry run)"
    jaco llvmpipe 1 "$secs" && R[jaco_llvmpipe_1]="$rate"
    jaco llvmpipe 2 "$secs" && R[jaco_llvmpipe_2]="$rate"
  else
    jaco nvidia 1 "$secs" && R[jaco_egl_1]="$rate"
    jaco llvmpipe 1 "$secs" && R[jaco_llvmpipe_1]="$rate"
    jaco nvidia "$many" "$secs" && R[jaco_egl_14]="$rate"
    jaco llvmpipe "$many" "$secs" && R[jaco_llvmpipe_14]="$rate"
  fi

  # ---- 4. the launcher run ----------------------------------------------------------------
  run_step
  return 0
}

# Python with torch for the dry run's PyTorch side: DEVICE_CHECK_DRY_PYTHON where set and its
# torch imports. (The project venv's torch does not: its CUDA wheels are left out on a CPU
# host, and libtorch_python needs them.)
dry_python() {
  local p="${DEVICE_CHECK_DRY_PYTHON:-}"
  if [ -n "$p" ] && "$p" -c 'import torch' 2>/dev/null; then echo "$p"; fi
  return 0
}

# jaco DRIVER N SECONDS: N env_bench processes side by side, one window; sets $rate (summed).
jaco() {
  local driver="$1" n="$2" secs="$3" i env_vars lead=4
  rate=na
  [ "$n" -gt 4 ] && lead=8
  if [ "$driver" = nvidia ]; then env_vars=("${nv_env[@]}"); else env_vars=("${mesa_env[@]}"); fi
  local at; at=$(awk -v t="$(date +%s.%N)" -v l="$lead" 'BEGIN { printf "%.3f", t + l }')
  local pids=()
  for i in $(seq 1 "$n"); do
    timeout -k 5 $((lead + secs + 30)) env "${env_vars[@]}" "$B/examples/env_bench" --quick --render-device "$driver" \
      --start-at "$at" "$secs" "$task" > "$logs/jaco-$driver-$n-$i.json" 2> "$logs/jaco-$driver-$n-$i.err" &
    pids+=($!)
  done
  local failed=0 p
  for p in "${pids[@]}"; do wait "$p" || failed=$((failed + 1)); done
  local summary
  summary="$(python3 - "$logs" "$driver" "$n" "$at" "$mesa_dir_expected" <<'EOF'
import json, sys
from pathlib import Path
logs, driver, n, at, mesa = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
want = "nvidia" if driver == "nvidia" else "llvmpipe"
rates, problems, libs, late = [], [], set(), []
for i in range(1, n + 1):
    text = (logs / f"jaco-{driver}-{n}-{i}.json").read_text().strip()
    if not text:
        problems.append(f"process {i}: no output")
        continue
    r = json.loads(text.splitlines()[-1])
    libs.update(r.get("gl_libs", []))
    if want not in r["renderers"]:
        problems.append(f"process {i} rendered with {r['renderers']}, not {want}")
    if driver != "nvidia" and not any(mesa in p for p in r.get("gl_libs", []) if "swrast" in p):
        problems.append(f"process {i} did not load the bundle's Mesa ({mesa})")
    rates.append(r["env_steps_per_s"])
    late.append(max(0.0, r.get("start_unix", at) - at))
if problems or len(rates) < n:
    print("na " + "; ".join(problems))
else:
    per = " ".join(f"{x:.0f}" for x in rates)
    print(f"{sum(rates):.1f} per process: {per}; latest start {max(late):.2f} s after the common one; "
          f"libs: {', '.join(sorted(p.rsplit('/', 1)[-1] for p in libs))}")
EOF
)"
  if [ "$failed" -gt 0 ]; then
    note "$driver x $n: $failed process(es) failed; first error:"
    for i in $(seq 1 "$n"); do
      if [ -s "$logs/jaco-$driver-$n-$i.err" ]; then tail -n 8 "$logs/jaco-$driver-$n-$i.err" | sed 's/^/     | /'; break; fi
    done
    return 1
  fi
  local value="${summary%% *}"
  note "$driver x $n: ${summary}"
  [ "$value" = na ] && return 1
  rate="$value"
}

run_step() {
  local config actors run_s warmup sets rid rundir
  if [ "$dry" = 1 ]; then
    config="deploy/configs/test.toml"; actors=""; run_s=20; warmup=5
  else
    config="deploy/configs/merl-reach-duplo.toml"; actors="${DEVICE_CHECK_ACTORS:-14}"
    run_s="${DEVICE_CHECK_RUN_S:-240}"
    local room=$(( $(left) - 70 ))
    [ "$room" -lt "$run_s" ] && run_s="$room"
    warmup=$(( run_s / 5 )); [ "$warmup" -gt 45 ] && warmup=45
  fi
  step "4. launcher run: $config$([ -n "$actors" ] && echo ", $actors actors"), ${run_s} s (figures after the first ${warmup} s)"
  if [ "$run_s" -lt 60 ] && [ "$dry" = 0 ]; then
    note "skipped: only $(left) s of the budget left"; return 1
  fi
  # The run directory: in the scratch folder for the dry run; on the machine's disk (the
  # repository copy's runs/, not /tmp, which may be memory) for the real one.
  rid="device-check-$(date +%s)"; rundir="$work/runs"; [ "$dry" = 0 ] && rundir="$root/runs"
  sets=(--set "run.dir=\"$rundir\"" --set "run.id=\"$rid\"" --set "run.max_seconds=$run_s"
        --set replay.stats_period_s=1.0 --set learner.run.metrics_every=20 --set run.progress_every_s=15)
  local env_vars render
  if [ "$dry" = 1 ]; then
    env_vars=("${mesa_env[@]}"); render=llvmpipe
  else
    # Paper sizes, as the config has them; DrQ-v2's update-to-data ratio (one update of batch
    # 256 per 4 env frames; action repeat 1 here); no evaluator (all actors train); no stop
    # by env steps; a replay of 200 000 steps (4.2 GB) so that the final replay checkpoint
    # stays small (capacity changes memory, not throughput).
    env_vars=("${nv_env[@]}"); render=nvidia
    sets+=(--actors "$actors" --set run.evaluators=0 --set run.max_env_steps=1000000000
           --set learner.run.updates_per_step=0.25 --set learner.run.device=\"cuda:0\"
           --set replay.capacity=200000)
  fi
  if timeout 60 env ${pre:+LD_PRELOAD="$pre"} "${env_vars[@]}" "$B/mmrl" "$config" --check "${sets[@]}" --set "actor.render_device=\"$render\"" > "$logs/run-check.log" 2>&1; then
    sets+=(--set "actor.render_device=\"$render\"")
    note "actor.render_device = \"$render\""
  else
    note "actor.render_device = \"$render\" not accepted (run without it; EGL vendor left to the environment):"
    tail -n 3 "$logs/run-check.log" | sed 's/^/     | /'
    [ "$render" = nvidia ] && env_vars+=(__EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json)
  fi
  local sampler=""
  if [ "$dry" = 0 ] && command -v nvidia-smi > /dev/null 2>&1; then
    ( while :; do
        printf '%s,%s\n' "$(date +%s)" "$(nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader,nounits 2>/dev/null | head -1)"
        sleep 3
      done ) > "$logs/gpu.csv" 2>/dev/null &
    sampler=$!
  fi
  local t_start; t_start=$(date +%s)
  timeout -k 30 $((run_s + 90)) env ${pre:+LD_PRELOAD="$pre"} "${env_vars[@]}" "$B/mmrl" "$config" "${sets[@]}" > "$logs/run.out" 2>&1
  local rc=$?
  [ -n "$sampler" ] && kill "$sampler" 2> /dev/null
  note "launcher exit $rc after $(( $(date +%s) - t_start )) s"
  grep -E "^mmrl: learner device|^warning" "$logs/run.out" | head -5 | sed 's/^/   /'
  R[learner_device]="$(sed -n 's/^mmrl: learner device: //p' "$logs/run.out" | head -1 | tr ' ' '_')"; R[learner_device]="${R[learner_device]:-na}"
  local dir="$rundir/$rid"
  if [ -d "$dir" ]; then
    mkdir -p "$logs/run"
    (cd "$dir" && find . -maxdepth 2 \( -name '*.csv' -o -name '*.toml' -o -name '*.txt' -o -name '*.log' \) -print0 |
      xargs -0 -r cp --parents -t "$logs/run") 2>/dev/null
    [ -f "$dir/summary.txt" ] && sed 's/^/   | /' "$dir/summary.txt" | head -40
  fi
  if [ "$rc" != 0 ]; then
    note "FAILED: the run did not end cleanly; last lines:"; tail -n 15 "$logs/run.out" | sed 's/^/     | /'
  fi
  [ -f "$dir/progress.csv" ] || { note "no progress.csv: no figures"; return 1; }
  python3 - "$dir" "$warmup" "$logs/gpu.csv" > "$work/run-figures.txt" 2> "$logs/run-figures.err" <<'EOF'
import sys, tomllib
from pathlib import Path
sys.path.insert(0, "benchmarks/scaling")
import report  # the scaling benchmark's parsing: steady rates, batch wait, policy lag

run, warmup, gpu = Path(sys.argv[1]), float(sys.argv[2]), Path(sys.argv[3])
progress = report.rows(run / "progress.csv")
env_rate = report.steady_rate(progress, warmup, "agent_step")
config = tomllib.loads((run / "config.toml").read_text())
repeat = config.get("env", {}).get("wrappers", {}).get("action_repeat", 1)
updates, wait, _ = report.learner_window(run, warmup)
lag_mean, lag_max, episodes = report.policy_lag(run, warmup)
frames = env_rate * repeat
print(f"env_steps_per_s={env_rate:.1f} action_repeat={repeat} frames_per_s={frames:.1f}")
print(f"updates_per_s={updates:.2f} batch_wait_share={wait:.4f} utd_measured={updates / frames if frames > 0 else float('nan'):.3f}")
print(f"policy_lag={lag_mean:.2f} policy_lag_max={lag_max} lag_episodes={episodes}")
print(f"env_steps_total={progress[-1]['env_steps']} updates_total={progress[-1]['updates']}")
if gpu.exists():
    start = float(progress[0]["unix_s"]) - float(progress[0]["wall_s"])
    util, mem = [], []
    for line in gpu.read_text().splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) >= 3 and parts[1] and float(parts[0]) - start >= warmup:
            try:
                util.append(float(parts[1])); mem.append(float(parts[2]))
            except ValueError:
                pass
    if util:
        print(f"gpu_util_mean={sum(util) / len(util):.1f} gpu_mem_max_mib={max(mem):.0f} gpu_samples={len(util)}")
EOF
  if [ ! -s "$work/run-figures.txt" ]; then
    note "FAILED to read the run's figures:"; tail -n 8 "$logs/run-figures.err" | sed 's/^/     | /'; return 1
  fi
  sed 's/^/   /' "$work/run-figures.txt"
  local k v
  for k in frames_per_s updates_per_s batch_wait_share policy_lag policy_lag_max utd_measured gpu_util_mean gpu_mem_max_mib; do
    v="$(kv "$k" "$work/run-figures.txt")"
    case "$v" in ""|nan) ;; *) R[$k]="$v" ;; esac
  done
  [ "$dry" = 0 ] && R[vs_drqv2]="$(ratio "${R[frames_per_s]}" "$drqv2_fps")"
  return 0
}

floor() { # floor NAME VALUE OP LIMIT -> met / NOT met / na
  awk -v v="$2" -v op="$3" -v l="$4" 'BEGIN { if (v == "na") print "na"; else if ((op == ">=" && v + 0 >= l) || (op == "<=" && v + 0 <= l)) print "met"; else print "NOT met" }'
}

table() {
  local many=14; [ "$dry" = 1 ] && many=2
  echo
  echo "== results ($([ "$dry" = 1 ] && echo "dry run on this host: CPU, small sizes; GPU figures na" || echo "${R[gpu]}"), $(elapsed) s)"
  printf '%-54s %-26s %s\n' "figure" "value" "floor / reference"
  printf '%-54s %-26s %s\n' "torch (machine / binaries built against)" "${R[torch]} / ${R[built_torch]}" "both 2.11.0"
  printf '%-54s %-26s %s\n' "learner device in the run" "${R[learner_device]}" ""
  printf '%-54s %-26s %s\n' "MERL update ms, tch (learner-bench)" "${R[merl_tch_ms]}" "$([ "$dry" = 1 ] && echo "batch 16, CPU" || echo "batch 256, cuda:0")"
  printf '%-54s %-26s %s\n' "MERL update ms, PyTorch (merl_torch.py)" "${R[merl_torch_ms]}" "same GPU, same torch"
  printf '%-54s %-26s %s\n' "MERL PyTorch/tch" "${R[merl_ratio]}" ">= 1.0 (tch no slower): $(floor x "${R[merl_ratio]}" ">=" 1.0)"
  printf '%-54s %-26s %s\n' "V-CoRAL update ms, tch / PyTorch" "${R[coral_tch_ms]} / ${R[coral_torch_ms]}" "$([ "$dry" = 1 ] && echo "16 x 16, CPU" || echo "32 x 32, cuda:0")"
  printf '%-54s %-26s %s\n' "V-CoRAL PyTorch/tch" "${R[coral_ratio]}" ">= 1.0 (tch no slower): $(floor x "${R[coral_ratio]}" ">=" 1.0)"
  printf '%-54s %-26s %s\n' "Jaco env steps/s, 1 process: NVIDIA EGL / llvmpipe" "${R[jaco_egl_1]} / ${R[jaco_llvmpipe_1]}" "84x84, physics + render + proprio"
  if [ "$dry" = 1 ]; then
    printf '%-54s %-26s %s\n' "Jaco env steps/s, 2 processes (dry run): llvmpipe" "${R[jaco_llvmpipe_2]}" "summed"
  fi
  printf '%-54s %-26s %s\n' "Jaco env steps/s, 14 processes: NVIDIA EGL / llvmpipe" "${R[jaco_egl_14]} / ${R[jaco_llvmpipe_14]}" "summed, same window"
  printf '%-54s %-26s %s\n' "run: env frames/s" "${R[frames_per_s]}" "$([ "$dry" = 1 ] && echo "test config, 1 actor" || echo ">= $((5 * drqv2_fps)) (5x DrQ-v2's 96): $(floor x "${R[frames_per_s]}" ">=" $((5 * drqv2_fps)))")"
  printf '%-54s %-26s %s\n' "run: updates/s (measured updates per frame)" "${R[updates_per_s]} (${R[utd_measured]})" "$([ "$dry" = 1 ] && echo "" || echo "set: 0.25 updates/frame, batch 256 (DrQ-v2's)")"
  printf '%-54s %-26s %s\n' "run: learner batch-wait share" "${R[batch_wait_share]}" "<= 0.05: $(floor x "${R[batch_wait_share]}" "<=" 0.05)"
  printf '%-54s %-26s %s\n' "run: GPU utilisation mean % / memory max MiB" "${R[gpu_util_mean]} / ${R[gpu_mem_max_mib]}" "nvidia-smi every 3 s"
  printf '%-54s %-26s %s\n' "run: policy lag, versions (mean / max)" "${R[policy_lag]} / ${R[policy_lag_max]}" "learner version at episode end - acting version"
  printf '%-54s %-26s %s\n' "run: frames/s / DrQ-v2's 96 (one V100)" "${R[vs_drqv2]}" ">= 5.0: $(floor x "${R[vs_drqv2]}" ">=" 5.0)"
  echo
  local name=device; [ "$dry" = 1 ] && name=device-dry-run
  echo "RESULT $name torch=${R[torch]} gpu=${R[gpu]} merl_tch_ms=${R[merl_tch_ms]} merl_torch_ms=${R[merl_torch_ms]} merl_ratio=${R[merl_ratio]} coral_ratio=${R[coral_ratio]} jaco_egl_1=${R[jaco_egl_1]} jaco_llvmpipe_1=${R[jaco_llvmpipe_1]} jaco_egl_14=${R[jaco_egl_14]} jaco_llvmpipe_14=${R[jaco_llvmpipe_14]} frames_per_s=${R[frames_per_s]} updates_per_s=${R[updates_per_s]} batch_wait_share=${R[batch_wait_share]} gpu_util_mean=${R[gpu_util_mean]} policy_lag=${R[policy_lag]} vs_drqv2=${R[vs_drqv2]}"
}

finish() {
  # Raw logs (not the checkpoints) back with the output; the unpacked dry-run bundle goes.
  tar -C "$work" -cJf "$outdir/logs.tar.xz" logs 2>/dev/null
  rm -rf "$work"
}

mesa_dir_expected="/.venv/mmrl-device/mesa/"
main 2>&1 | tee "$outdir/device-check.txt"
rc=${PIPESTATUS[0]}
finish
exit "$rc"
