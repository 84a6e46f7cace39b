#!/usr/bin/env bash
# The GPU work of one session, for the device machine (no package index; see ../shared/gpu).
# Two calls on the same warm machine, because Warp (56 MB) and av (30 MB) don't fit one upload:
#
#   kernels: carry .gpu/warp.tar.xz .gpu/setup.sh .gpu-extra/torch_cluster-1.6.3.tar.gz
#            CUDA tests (no av, no Warp CPU backend), then every kernel benchmark beside its
#            reference (torch_cluster's FPS operator JIT-built from its sdist in the background)
#   fps:     the same carry as kernels: the goals, the FPS tests and planner sweeps (a short lease)
#   fps500:  the same carry: the kernels tested (no av), the 500-frame FPS and the online step timed,
#            the block kernel's plans swept and profiled
#   short:   the same carry: the replay tests and the goals without torch_cluster (four minutes)
#   quick:   the same carry: the defaults the last sweep chose, tested, and the goals they move
#   sampling_ab: the same carry, with .gpu-extra/old/ (kernels/sampling.py, samplesort.py before
#            the change) and .gpu-extra/cuda-cache-old.tar.xz: the random sample new against old
#   sampling: the same carry (torch_cluster not needed): random sampling's orderings, tested,
#            timed, on a kernel timeline and under ncu; fuse + crop and its host work (about
#            five minutes)
#   (any mode: carry .gpu-extra/cuda-cache.tar.xz too, the kernels prebuilt here for sm_90)
#   nvdec:   carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz .gpu-extra/pynvc.tar.xz after
#            fps: the NVDEC probes (PyAV's hwaccel, PyNvVideoCodec), e2e, NVDEC's tests (a short lease)
#            (pynvc.tar.xz, made here: `pip download --no-deps --only-binary=:all: --python-version 3.12
#            --platform manylinux_2_28_x86_64 PyNvVideoCodec==2.2.4`, its PyNvVideoCodec/ (the cp312
#            modules, __init__.py, decoders/, transcoder/, libavformat.so.63, libavutil.so.61) and
#            pynvvideocodec./ packed with `tar -cJf`: 3 MB against the wheel's 27)
#   warp_tests: carry .gpu/warp.tar.xz .gpu/setup.sh: the kernels' CUDA tests (no av), then an av mode
#   decode_ceiling: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz .gpu-extra/tex after a Warp
#            call: the decoders alone and the job K at once on a textured episode, spin or blocking waits
#   mixed_cli: the carry of decode_ceiling: `warp-obs pcd` over 32 textured episodes, CPU decoding,
#            mixed and NVDEC; then the job's split and the loaders' steps on NVDEC
#   mixed_long: the carry of decode_ceiling: `warp-obs pcd` over 96 textured episodes, cpu and mixed
#   switch:  the carry of decode_ceiling: the NVDEC loaders and the job under Python's thread switch
#            intervals (WARP_OBS_SWITCH_INTERVAL)
#   textured: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz after a Warp call: NVDEC
#            against CPU decoding on a textured episode encoded at x265's default preset
#   nvdec_e2e: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz after a Warp call: NVDEC's
#            tests and the job, NVDEC against CPU decoding
#   nvdec_loaders: the carry of nvdec_e2e: the job's six loaders without the job, NVDEC's steps
#   nvdec_workers: the carry of nvdec_e2e: the node's rate with 1-8 episodes converting at once,
#            and the job's episode through the loaders alone
#   memory:  the carry of nvdec_e2e: one episode's GPU memory (a worker's), then the GPU's with 8 at once
#   workers_cli: the carry of nvdec_e2e: 6 episodes at once with CPU decoding's RGB both ways, then
#            `warp-obs pcd` over 16 episodes one at a time, auto and 8 at once (bench/cli_workers.py)
#   fuse_quick: the kernels' carry: fuse + crop and its host work (about two minutes)
#   nvdec_scaling: carry .gpu/av .gpu/setup.sh .gpu-extra/pynvc.tar.xz (no Warp: a fresh machine
#            will do): one stream in 1-14 threads by PyNvVideoCodec and PyAV, decoder use logged
#   video:   carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz
#            Warp's CPU backend back in place, the CPU==CUDA tests, the video and offline tests,
#            the NVDEC context check and probe, the end-to-end benchmark
#
# Usage there: . .gpu/setup.sh && python -m pip install --no-deps --no-build-isolation --no-index -q -e . &&
#              BUDGET=<seconds> bash bench/gpu_session.sh kernels|video|quick|sampling|sampling_ab|warp_tests|decode_ceiling|mixed_cli|mixed_long|switch|textured|short|fps|fps500|nvdec|nvdec_e2e|nvdec_loaders|nvdec_workers|workers_cli|memory|fuse_quick|nvdec_scaling
# BUDGET (default 540): the mode's whole time; set it to the call's limit less a margin, so that
# a short lease still brings back the first steps (quick: a 3-minute lease's worth).
# Logs go to $OUT (what the call brings back).
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
step() { echo "=== $(date +%T) $*" | tee -a "$OUT/summary.txt"; }
# BUDGET seconds for the whole mode (the call's limit, less a margin for the files to come back):
# `within T cmd` runs cmd for at most T seconds and never past the budget; past it, skips
DEADLINE=$((SECONDS + ${BUDGET:-540}))
within() {
  local t=$1 left=$((DEADLINE - SECONDS)); shift
  if ((left < 10)); then echo "skipped (budget spent): $*" | tee -a "$OUT/summary.txt"; return 0; fi
  timeout $((t < left ? t : left)) "$@"
}
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv | tee -a "$OUT/summary.txt"
# On the node, `pip install -e .` left warp_obs importable from the work tree only, without
# the kernels/ -> warp_obs.kernels and bench/ -> warp_obs.bench mapping of pyproject.toml:
# `pip` there is not the venv's (`python -m pip show warp-obs` found nothing; session 5,
# 2026-12-15), so install with `python -m pip`. Should the mapping still be missing, this tree
# is a throwaway copy: link the two in, and record why for the notes.
if ! python -c "import warp_obs.kernels, warp_obs.bench" 2>/dev/null; then
  { echo "editable mapping inactive: $(python -c 'import site, sys; print("user site", site.ENABLE_USER_SITE, "| prefix", sys.prefix)')";
    python -m pip show -f warp-obs 2>/dev/null | grep -iE "^location|editable|finder|\.pth" | head -5; } | tee -a "$OUT/summary.txt"
  ln -sfn ../kernels warp_obs/kernels && ln -sfn ../bench warp_obs/bench
fi

# cubins built off the node (python -m warp_obs.bench.cuda_cache): Warp loads them instead of
# compiling every module at first use; a module whose hash differs is compiled as before
if [[ -f .gpu-extra/cuda-cache.tar.xz ]]; then
  cache=${WARP_CACHE_PATH:-$HOME/.cache/warp}
  mkdir -p "$cache" && tar -C "$cache" -xJf .gpu-extra/cuda-cache.tar.xz &&
    echo "kernel cache: $(tar -tJf .gpu-extra/cuda-cache.tar.xz | grep -c cubin) prebuilt modules in $cache" | tee -a "$OUT/summary.txt"
fi
MODE=${1:-kernels}
[[ $MODE == nvdec_scaling ]] || step "warm-up (kernel cache)"
[[ $MODE == nvdec_scaling ]] || within 200 python -c "import time, warp_obs as wo; t = time.perf_counter(); wo.warmup(('cuda:0',)); print(f'warmup {time.perf_counter() - t:.1f} s')" 2>&1 | tail -1 | tee -a "$OUT/summary.txt"

# torch_cluster.fps (the seed's FPS), where its sdist is carried: its full build took over 4
# minutes here (session 5), so the FPS operator alone is JIT-built (bench/tc_fps.py) in the
# background while the tests run; wait_torch_cluster T waits at most T seconds for it
TC_PID=
start_torch_cluster() {
  [[ -f .gpu-extra/torch_cluster-1.6.3.tar.gz ]] || return 0
  mkdir -p /tmp/tc && tar -C /tmp/tc -xzf .gpu-extra/torch_cluster-1.6.3.tar.gz
  export WARP_OBS_TORCH_CLUSTER_SRC=/tmp/tc/torch_cluster-1.6.3 TORCH_CUDA_ARCH_LIST=9.0
  (python -m warp_obs.bench.tc_fps "$WARP_OBS_TORCH_CLUSTER_SRC" >"$OUT/torch_cluster_build.log" 2>&1
    echo "rc=$?" >>"$OUT/torch_cluster_build.log") &
  TC_PID=$!
}
wait_torch_cluster() {
  [[ -n $TC_PID ]] || return 0
  step "waiting for the torch_cluster FPS build"
  within "$1" tail --pid="$TC_PID" -f /dev/null
  tail -2 "$OUT/torch_cluster_build.log" | tee -a "$OUT/summary.txt"
}

# Warp's CPU compiler, left out of the bundle: back in place when the call carries it
cpu_backend() {
  if [[ -f .gpu-extra/warp-clang.so.xz && ! -f /tmp/site/warp/bin/warp-clang.so ]]; then
    xz -dc .gpu-extra/warp-clang.so.xz >/tmp/site/warp/bin/warp-clang.so
  fi
}

# the CUDA tests of the files (and pytest options) given, for at most $1 seconds, the last $2
# lines of their log shown
pytest_cuda() {
  local t=$1 n=$2
  shift 2
  within "$t" python -m pytest -q -p no:cacheprovider "$@" -k "not cpu_and_cuda" 2>&1 | tee "$OUT/pytest_cuda.log" | tail -"$n"
}

# fuse + crop (bench/fused.py: the pose check's two orders, the pixels-a-thread sweep) for at most
# $1 seconds, then its host work (bench/host_overhead.py) for at most $2
bench_fuse() {
  within "$1" python -m warp_obs.bench.fused --device cuda 2>&1 | tee -a "$OUT/bench.log"
  within "$2" python -m warp_obs.bench.host_overhead --device cuda 2>&1 | tee -a "$OUT/bench.log"
}

# the online cloud's FPS under ncu (bench/profile_rounds.py: the planner's plan, the other
# picker, a key step), with the stall reasons of every profiled kernel (WarpStateStats alone
# gives their sum); skipped where the node has no ncu
ncu_rounds() {
  command -v ncu >/dev/null || return 0
  step "ncu: a rounds round, both pickers, against a key step (the online cloud)"
  within 60 ncu --profile-from-start off --section SpeedOfLight --section WarpStateStats --section LaunchStats \
    --metrics "regex:smsp__average_warps_issue_stalled_.*_per_issue_active\.ratio" \
    -k "regex:fps_rounds|fps_grid|fps_warp" python -m warp_obs.bench.profile_rounds >"$OUT/ncu_rounds.txt" 2>&1
  grep -iE "fps_|Duration|Throughput|stall|Warp Cycles|Registers|Local|ERR" "$OUT/ncu_rounds.txt" | cut -c1-220 | head -90
}

case "$MODE" in
warp_tests)
  # carry .gpu/warp.tar.xz .gpu/setup.sh .gpu-extra/cuda-cache.tar.xz: the kernels' CUDA tests
  # (no av) at the code as it lands; short, and it leaves Warp on the machine for an av call
  step "CUDA tests of the kernels (no av)"
  pytest_cuda 200 8 tests/test_downsample.py tests/test_pointcloud.py tests/test_segmentation.py \
    tests/test_transforms_depth.py tests/test_blockreduce.py tests/test_replay.py tests/test_cuda_streams.py \
    tests/test_views.py tests/test_fps_plans.py tests/test_plans.py
  ;;
decode_ceiling)
  # after a Warp call on the same machine: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz
  # .gpu-extra/tex (textured episodes 10, FRAMES frames, and 11, 30 frames, written off the node:
  # `write_episode(".gpu-extra/tex", frames=500, episode_id=10, detail=0.3, preset=None)`).
  # What each decoder gives an episode's six streams with nothing else running (K processes at
  # once, CPU cost beside the rate), then the job K at once, each under the driver's spinning
  # waits and under blocking ones (WARP_OBS_CUDA_SCHED), the decoders' use logged
  cpu_backend
  rm -rf /tmp/tex && cp -r .gpu-extra/tex /tmp/tex
  find /tmp/tex -name "episode_00000010.mp4" -printf "%s bytes %p\n" | sed "s|/tmp/tex/||" | tee -a "$OUT/summary.txt"
  step "NVDEC tests (the loader's one opening, the waits' setting)"
  pytest_cuda 120 8 tests/test_nvdec.py
  nvidia-smi dmon -s u -d 1 -o T >"$OUT/dmon.txt" 2>&1 &
  DMON=$!
  step "the decoders alone: an episode's six streams in K processes at once"
  within 170 python -m warp_obs.bench.nvdec_ceiling --episode /tmp/tex --procs ${CEIL_PROCS:-1 8} \
    --decoders nvdec cpu --sched auto blocking 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  step "the job on the textured episode, K at once"
  within 200 python -m warp_obs.bench.e2e_workers --data /tmp/tex --frames "${FRAMES:-500}" --workers ${WORKERS:-1 8} \
    --decoders cpu nvdec --sched auto blocking 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  step "the job, both kinds of decoder at once (even workers NVDEC, odd ones CPU)"
  within 80 python -m warp_obs.bench.e2e_workers --data /tmp/tex --frames "${FRAMES:-500}" --workers 8 \
    --decoders mixed --sched auto blocking 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  kill "$DMON" 2>/dev/null
  ;;
mixed_cli)
  # after a Warp call on the same machine: the carry of decode_ceiling. `warp-obs pcd` over 32
  # copies of the textured episode, 8 at once, CPU decoding against both kinds at once (mixed)
  # and NVDEC alone; mixed 12 at once; then where an NVDEC episode's time goes (the job's split,
  # the loaders' steps a frame)
  cpu_backend
  rm -rf /tmp/tex && cp -r .gpu-extra/tex /tmp/tex
  nvidia-smi dmon -s u -d 1 -o T >"$OUT/dmon.txt" 2>&1 &
  DMON=$!
  step "warp-obs pcd, 32 textured episodes, 8 at once: cpu, mixed, nvdec"
  within 200 python -m warp_obs.bench.cli_workers --data /tmp/tex --source-episode 10 --episodes 32 --at-once 8 \
    --decoder cpu mixed nvdec --no-reference 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  step "warp-obs pcd, the same, mixed 12 at once"
  within 70 python -m warp_obs.bench.cli_workers --data /tmp/tex --source-episode 10 --episodes 32 --at-once 12 \
    --decoder mixed --no-reference 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  kill "$DMON" 2>/dev/null
  step "bench e2e on the textured episode (the split; the seed's path beside it)"
  within 100 python -m warp_obs.bench.e2e --device cuda --data /tmp/tex --frames "${FRAMES:-500}" --detail 0.3 \
    --preset default --decoders nvdec cpu --rounds 1 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  step "the loaders alone on the textured episode (NVDEC's steps a frame)"
  within 90 python -m warp_obs.bench.nvdec_loaders --episode /tmp/tex --frames "${FRAMES:-500}" 2>&1 |
    grep -v Deprecation | tee "$OUT/loaders.log"
  ;;
switch)
  # after a Warp call on the same machine: the carry of decode_ceiling. Python's thread switch
  # interval (5 ms) against the NVDEC loaders' collapse (six streams 116 frames/s each where one
  # alone gives 1,076-1,476 and the bare decoders 876): the loaders, then the job K at once
  cpu_backend
  rm -rf /tmp/tex && cp -r .gpu-extra/tex /tmp/tex
  SW=${SWITCHES:-0.005 0.001 0.0002}
  step "the loaders alone, six streams, switch intervals $SW"
  within 120 python -m warp_obs.bench.nvdec_loaders --episode /tmp/tex --frames "${FRAMES:-500}" --switch $SW 2>&1 |
    grep -v Deprecation | tee "$OUT/loaders.log"
  step "the job K at once, NVDEC, switch intervals $SW"
  within 150 python -m warp_obs.bench.e2e_workers --data /tmp/tex --frames "${FRAMES:-500}" --workers 1 8 \
    --decoders nvdec --switch $SW 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  step "the job 8 at once, CPU decoding and mixed, switch intervals $SW"
  within 150 python -m warp_obs.bench.e2e_workers --data /tmp/tex --frames "${FRAMES:-500}" --workers 8 \
    --decoders cpu mixed --switch $SW 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  ;;
mixed_long)
  # after a Warp call on the same machine: the carry of decode_ceiling. `warp-obs pcd` over 96
  # copies of the textured episode (start-up and the last round weigh less than over 32): CPU
  # decoding and mixed 8 at once, mixed 12 at once
  cpu_backend
  rm -rf /tmp/tex && cp -r .gpu-extra/tex /tmp/tex
  step "warp-obs pcd, 96 textured episodes, 8 at once: cpu, mixed"
  within 240 python -m warp_obs.bench.cli_workers --data /tmp/tex --source-episode 10 --episodes 96 --at-once 8 \
    --decoder cpu mixed --no-reference 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  step "warp-obs pcd, the same, mixed 12 at once"
  within 120 python -m warp_obs.bench.cli_workers --data /tmp/tex --source-episode 10 --episodes 96 --at-once 12 \
    --decoder mixed --no-reference 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  ;;
textured)
  # after a Warp call on the same machine: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz.
  # NVDEC against CPU decoding where the rgb videos carry residuals: an episode whose surfaces
  # are textured (--detail), encoded with x265's default preset as BEHAVIOR's are (the other
  # modes' episodes are flat colours at "ultrafast", the cheapest streams to decode on a CPU)
  cpu_backend
  FR=${FRAMES:-500}
  TEX="--data /tmp/tex --frames $FR --detail ${DETAIL:-0.3} --preset default"
  step "bench e2e_workers on the textured episode (written first), CPU decoding: ${WORKERS:-1 8} workers"
  within 200 python -m warp_obs.bench.e2e_workers $TEX --workers ${WORKERS:-1 8} --decoders cpu 2>&1 |
    grep -v Deprecation | tee -a "$OUT/bench.log"
  find /tmp/tex -name "episode_00000010.mp4" -printf "%s bytes %p\n" | sed "s|/tmp/tex/||" | tee -a "$OUT/summary.txt"
  step "bench e2e_workers on the textured episode, NVDEC: ${WORKERS:-1 8} workers"
  within 150 python -m warp_obs.bench.e2e_workers $TEX --workers ${WORKERS:-1 8} --decoders nvdec 2>&1 |
    grep -v Deprecation | tee -a "$OUT/bench.log"
  step "the loaders alone on the textured episode"
  within 90 python -m warp_obs.bench.nvdec_loaders --episode /tmp/tex --frames "$FR" 2>&1 |
    grep -v Deprecation | tee "$OUT/loaders.log"
  step "bench e2e on the textured episode (the split; the seed's path beside it)"
  within 120 python -m warp_obs.bench.e2e --device cuda $TEX --decoders nvdec cpu --rounds 1 2>&1 |
    tee -a "$OUT/bench.log"
  ;;
nvdec_e2e)
  # after a Warp call on the same machine: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz.
  # NVDEC's tests, then the job with NVDEC and with CPU decoding (session 21 ran the job's kernels
  # on a stream of their own against torch's default one here: no gain, so it was not kept)
  cpu_backend
  if [[ ${NVDEC_TESTS:-1} == 1 ]]; then  # NVDEC_TESTS=0: the job alone (tests already run on this code)
    step "pytest: NVDEC against CPU decoding"
    within 150 python -m pytest -q -p no:cacheprovider tests/test_nvdec.py 2>&1 | tee "$OUT/pytest_video.log" | tail -8
  fi
  step "bench e2e (1000 frames: ${DECODERS:-nvdec nvdec-sync cpu})"
  within 300 python -m warp_obs.bench.e2e --device cuda --frames 1000 --data /tmp/e2e \
    --decoders ${DECODERS:-nvdec nvdec-sync cpu} 2>&1 | tee -a "$OUT/bench.log"
  ;;
nvdec_loaders)
  # after a Warp call on the same machine: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz.
  # The job's six loaders without the job (NVDEC and CPU decoding), and an NVDEC thread's steps
  cpu_backend
  step "the loaders alone (one stream, an episode's six; NVDEC, CPU)"
  within "${LOADERS_S:-240}" python -m warp_obs.bench.nvdec_loaders --frames "${FRAMES:-600}" 2>&1 |
    grep -v Deprecation | tee "$OUT/loaders.log"
  ;;
memory)
  # after a Warp call on the same machine: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz.
  # what one episode's conversion holds on the GPU (a worker of --episodes-per-gpu), then the node's
  # GPU memory while `warp-obs pcd` converts 8 episodes at once
  cpu_backend
  step "bench gpu_memory (one 500-frame episode: CPU decoding, NVDEC, the seed's path)"
  within 150 python -m warp_obs.bench.gpu_memory --data /tmp/mem 2>&1 | grep -v -i deprecat | tee -a "$OUT/bench.log"
  step "the GPU's memory while warp-obs pcd converts 8 copies at once"
  nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 250 >"$OUT/memory_used.log" &
  SMI=$!
  within 150 python -m warp_obs.bench.cli_workers --data /tmp/mem --source-episode 10 --episodes 8 \
    --at-once 8 --no-reference 2>&1 | grep -v -i deprecat | tee -a "$OUT/bench.log"
  kill "$SMI"
  echo "peak memory.used while 8 converted: $(sort -n "$OUT/memory_used.log" | tail -1) MiB" | tee -a "$OUT/summary.txt"
  ;;
workers_cli)
  # after a Warp call on the same machine: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz.
  # CPU decoding's RGB both ways with 6 episodes at once (where session 26's node stopped gaining),
  # then the CLI as a user runs it over 16 episodes: one at a time, auto (session 26's rule), 8
  cpu_backend
  step "bench e2e_workers (6 workers, CPU decoding's RGB by the planes and by swscale, twice)"
  within 150 python -m warp_obs.bench.e2e_workers --frames 1000 --data /tmp/e2e --workers 6 \
    --decoders cpu-planes cpu-swscale cpu-planes cpu-swscale 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  step "bench cli_workers (warp-obs pcd over 16 copies of the 1000-frame episode: 1, auto, 8 at once)"
  within 240 python -m warp_obs.bench.cli_workers --data /tmp/e2e --source-episode 10 --episodes 16 \
    --at-once 1 auto 8 2>&1 | grep -v -i deprecat | tee -a "$OUT/bench.log"
  ;;
nvdec_workers)
  # after a Warp call on the same machine: carry .gpu/av .gpu/setup.sh .gpu-extra/warp-clang.so.xz.
  # The node's rate with several episodes converting at once (K worker processes on the GPU),
  # NVDEC and CPU decoding; then the job's own streams through the six loaders alone (their
  # rate bounds one episode: session 22, 1,318 frames/s in all, 220 an episode, the job 257)
  cpu_backend
  step "bench e2e_workers (1000-frame episodes; NVDEC: 1, 2, 4, 8 workers)"
  within 200 python -m warp_obs.bench.e2e_workers --frames 1000 --data /tmp/e2e --workers 1 2 4 8 \
    --decoders nvdec 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  # the loaders alone, CPU decoding's rgb both ways (the kept pixels' planes converted on the
  # GPU, the default since a2d10a6, and swscale's whole frame as before)
  step "the loaders alone on the job's episode (its head camera and a wrist)"
  within "${LOADERS_S:-120}" python -m warp_obs.bench.nvdec_loaders --episode /tmp/e2e 2>&1 |
    grep -v Deprecation | tee "$OUT/loaders.log"
  step "bench e2e_workers (CPU decoding: 1, 2, 4 workers)"
  within 120 python -m warp_obs.bench.e2e_workers --frames 1000 --data /tmp/e2e --workers 1 2 4 \
    --decoders cpu 2>&1 | grep -v Deprecation | tee -a "$OUT/bench.log"
  ;;
fuse_quick)
  # a short lease: fuse + crop (the pose check's two orders), its host work, the replay tests
  step "pytest on CUDA (point clouds, replayed calls)"
  pytest_cuda 60 5 tests/test_pointcloud.py tests/test_plans.py
  step "bench fused, host_overhead"
  bench_fuse 60 30
  ;;
nvdec_scaling)
  # no Warp needed (a fresh machine will do): carry .gpu/av .gpu/setup.sh .gpu-extra/pynvc.tar.xz.
  # Why six streams stop near 450 episode frames/s whatever decodes them (session 20): the same
  # stream in 1-14 threads, by both NVDEC bindings, with the decoders' utilisation logged
  nvidia-smi -q | grep -iE "Product Name|MIG Mode|Current +:|Pending +:|Decoder|Encoder|Virtualization|Clocks Event" |
    head -30 | tee -a "$OUT/summary.txt"
  if [[ -f .gpu-extra/pynvc.tar.xz && ! -d /tmp/site/PyNvVideoCodec ]]; then
    tar -C /tmp/site -xJf .gpu-extra/pynvc.tar.xz
  fi
  nvidia-smi dmon -s u -d 1 -o T >"$OUT/dmon.txt" 2>&1 &
  DMON=$!
  step "NVDEC scaling (PyNvVideoCodec, PyAV; depth 720 and rgb 480; CPU for scale)"
  within "${SCALING_S:-300}" python -m bench.pynvc_probe --scaling --frames "${FRAMES:-600}" 2>&1 | grep -v Deprecation |
    tee "$OUT/scaling.log"
  kill "$DMON" 2>/dev/null
  step "decoder utilisation (nvidia-smi dmon: sm mem enc dec, %)"
  awk 'NR <= 2 || $0 !~ /^#/' "$OUT/dmon.txt" | head -200 | tee -a "$OUT/summary.txt" | tail -40
  ;;
quick)
  # a short lease (BUDGET of 4 to 5 minutes): the defaults chosen from the last sweep (the warp
  # picker and its block count, two pixels a thread), tested on CUDA, then the goals they move
  # (the online step beside torch_cluster when its sdist is carried, built meanwhile)
  start_torch_cluster
  step "pytest on CUDA (quick: FPS plans, point clouds, replayed calls)"
  pytest_cuda 80 15 tests/test_fps_plans.py tests/test_pointcloud.py tests/test_plans.py
  wait_torch_cluster 90
  step "bench online"
  within 50 python -m warp_obs.bench.online --device cuda 2>&1 | tee -a "$OUT/bench.log"
  step "bench fused, host_overhead"
  bench_fuse 45 20
  step "bench fps_tune (one fused frame)"
  within 25 python -m warp_obs.bench.fps_tune --device cuda --clouds 1 --points 61200 --budget 6 2>&1 | tee -a "$OUT/bench.log"
  ncu_rounds
  ;;
kernels)
  # in order of what the issues need most, each step cut to the time left (BUDGET seconds in all)
  start_torch_cluster
  step "pytest on CUDA (video, offline and CPU-backend tests run in the video call)"
  pytest_cuda 170 25 tests --maxfail=20 \
    --ignore=tests/test_cpu_blocks.py --ignore=tests/test_video.py --ignore=tests/test_offline.py \
    --ignore=tests/test_packaging_cli.py --ignore=tests/test_seed_parity.py --ignore=tests/test_cluster_job.py \
    --ignore=tests/test_ray_job.py --ignore=tests/test_color_kernels.py --ignore=tests/test_nvdec.py
  step "bench fps_tune (the online cloud: rounds, exchanges, widths, forms and polls against one block)"
  within 40 python -m warp_obs.bench.fps_tune --device cuda --clouds 1 --points 172800 --budget 15 2>&1 | tee -a "$OUT/bench.log"
  wait_torch_cluster 60
  step "bench online"
  within 80 python -m warp_obs.bench.online --device cuda 2>&1 | tee -a "$OUT/bench.log"
  for b in fused host_overhead; do
    step "bench $b"
    within 45 python -m warp_obs.bench.$b --device cuda 2>&1 | tee -a "$OUT/bench.log"
  done
  step "bench fps_tune (one fused frame, 61,200 points)"
  within 25 python -m warp_obs.bench.fps_tune --device cuda --clouds 1 --points 61200 --budget 8 2>&1 | tee -a "$OUT/bench.log"
  step "bench fps_tune (500 clouds: the block kernel with one-barrier block operations first)"
  within 25 python -m warp_obs.bench.fps_tune --device cuda --budget 4 2>&1 | tee -a "$OUT/bench.log"
  step "bench downsample"
  within 100 python -m warp_obs.bench.downsample --device cuda 2>&1 | tee -a "$OUT/bench.log"
  step "bench segmentation"
  within 40 python -m warp_obs.bench.segmentation --device cuda 2>&1 | tee -a "$OUT/bench.log"
  step "bench fps_tune (8 clouds of 61,200)"
  within 30 python -m warp_obs.bench.fps_tune --device cuda --clouds 8 --budget 8 2>&1 | tee -a "$OUT/bench.log"
  if command -v ncu >/dev/null; then
    step "ncu: what bounds the batch kernels (fuse, random sampling, segmentation lookup, FPS)"
    within 100 ncu --profile-from-start off --section SpeedOfLight --launch-count 20 \
      -k "regex:fuse_depth|sample_candidates|sort_candidates|count_kernel|offsets_kernel|scatter_kernel|sort_buckets|lookup_ids|fps_coop" \
      python -m warp_obs.bench.profile_cuda >"$OUT/ncu.txt" 2>&1
    grep -E "fuse_depth|sample_cand|sort_cand|count_k|offsets_k|scatter_k|sort_buckets|lookup_ids|fps_coop|Duration|Memory Throughput|DRAM Through|Compute \(SM\)|ERR" \
      "$OUT/ncu.txt" | head -80
  fi
  step "bench fps_tune (500 clouds, the rest of the sweep)"
  within 40 python -m warp_obs.bench.fps_tune --device cuda --budget 12 2>&1 | tee -a "$OUT/bench.log"
  ;;
short)
  # a lease of about four minutes (the device budget's last): the new replay on CUDA, tested,
  # then the goals that need no torch_cluster: fuse + crop, its host work, random sampling, online
  step "pytest on CUDA (short: replayed calls, random sampling)"
  pytest_cuda 70 12 tests/test_plans.py tests/test_downsample.py
  step "bench fused, host_overhead, random sampling, online"
  bench_fuse 40 20
  within 30 python -m warp_obs.bench.downsample --device cuda --only random 2>&1 | tee -a "$OUT/bench.log"
  within 50 python -m warp_obs.bench.online --device cuda 2>&1 | tee -a "$OUT/bench.log"
  ;;
sampling_ab)
  # the random sample's kernels as they are against the files in .gpu-extra/old/ (carried:
  # kernels/sampling.py and samplesort.py of the commit before), in one run: the CUDA tests,
  # then the call and its steps timed new, old, new (the old modules' cubins from
  # .gpu-extra/cuda-cache-old.tar.xz where carried), then the registers and stack as compiled
  if [[ -f .gpu-extra/cuda-cache-old.tar.xz ]]; then
    tar -C "${WARP_CACHE_PATH:-$HOME/.cache/warp}" -xJf .gpu-extra/cuda-cache-old.tar.xz
  fi
  step "pytest on CUDA (random sampling, replayed calls, streams)"
  pytest_cuda 80 12 tests/test_downsample.py tests/test_plans.py tests/test_cuda_streams.py tests/test_replay.py
  mkdir -p /tmp/new_kernels && cp kernels/sampling.py kernels/samplesort.py /tmp/new_kernels/
  for form in new old new; do
    if [[ $form == old ]]; then cp .gpu-extra/old/sampling.py .gpu-extra/old/samplesort.py kernels/;
    else cp /tmp/new_kernels/sampling.py /tmp/new_kernels/samplesort.py kernels/; fi
    step "bench random sampling and its steps: $form kernels"
    within 40 python -m warp_obs.bench.downsample --device cuda --only random 2>&1 | sed "s/^/[$form] /" | tee -a "$OUT/bench.log"
    within 60 python -m warp_obs.bench.sample_phases --device cuda 2>&1 | sed "s/^/[$form] /" | tee -a "$OUT/bench.log"
  done
  if command -v cuobjdump >/dev/null; then
    find "${WARP_CACHE_PATH:-$HOME/.cache/warp}" -name "*.cubin" -path "*samplesort*" |
      while read -r f; do echo "$f"; cuobjdump --dump-resource-usage "$f" 2>&1 | grep -E "Function|REG" | head -12; done \
      >"$OUT/resource_usage.txt"
  fi
  ;;
sampling)
  # a short lease: random sampling's orderings (four launches, or one a sample at three block
  # widths) tested on CUDA, timed, laid out on a kernel timeline and under ncu
  step "pytest on CUDA (random sampling, replayed calls, streams)"
  pytest_cuda 80 12 tests/test_downsample.py tests/test_plans.py tests/test_cuda_streams.py
  # the goal's figure (the call) before the steps, for a lease cut short
  step "bench random sampling (every ordering, the call with each counting sort)"
  within 40 python -m warp_obs.bench.downsample --device cuda --only random 2>&1 | tee -a "$OUT/bench.log"
  step "bench h5_write (the offline job's HDF5 writer alone, on the node's CPUs)"
  within 25 python -m warp_obs.bench.h5_write 2>&1 | tee -a "$OUT/bench.log"
  step "bench sample_phases (the one-launch sample step by step, then the library's kernel)"
  within 60 python -m warp_obs.bench.sample_phases --device cuda 2>&1 | tee -a "$OUT/bench.log"
  step "bench fused, host_overhead (the pose check after the launches, on a side stream)"
  bench_fuse 45 20
  step "kernel timelines (random sampling by each counting sort, fuse + crop)"
  within 40 python -m warp_obs.bench.profile_timeline --device cuda 2>&1 | tee -a "$OUT/timeline.log" | head -60
  if command -v ncu >/dev/null; then
    step "ncu: the sampling kernels"
    within 90 ncu --profile-from-start off --section SpeedOfLight --section Occupancy --section LaunchStats \
      --section WarpStateStats -k "regex:sample_|count_kernel|offsets_kernel|scatter_kernel|sort_buckets|gather_rows" \
      python -m warp_obs.bench.profile_cuda >"$OUT/ncu_sampling.txt" 2>&1
    grep -iE "sample_|count_k|offsets_k|scatter_k|sort_buckets|gather_rows|Duration|Throughput|Occupancy|Registers|Shared Memory|Block Size|Stall|ERR" \
      "$OUT/ncu_sampling.txt" | cut -c1-200 | head -120
  fi
  ;;
fps500)
  # the 500-frame FPS (the block kernel): every kernel test file that needs no av on CUDA, the
  # FPS timed beside the plain torch FPS, the online step (the grid kernels share its relax),
  # the block kernel's plans swept on the same fused frames, then the kernel under ncu, all
  # 4,096 steps (a prefix of them would over-weight the first steps, which refresh the most);
  # torch_cluster (when carried) JIT-builds meanwhile, for the 10x goal in the same run
  start_torch_cluster
  step "pytest on CUDA (every kernel test file that needs no av)"
  pytest_cuda 150 12 tests/test_downsample.py tests/test_pointcloud.py tests/test_segmentation.py \
    tests/test_transforms_depth.py tests/test_blockreduce.py tests/test_replay.py tests/test_cuda_streams.py \
    tests/test_views.py tests/test_fps_plans.py tests/test_plans.py
  wait_torch_cluster 60
  step "bench FPS, 500 fused frames (torch FPS and torch_cluster beside it)"
  within 90 python -m warp_obs.bench.downsample --device cuda --only fps 2>&1 | tee -a "$OUT/bench.log"
  step "bench online"
  within 80 python -m warp_obs.bench.online --device cuda 2>&1 | tee -a "$OUT/bench.log"
  step "bench fps_tune (500 fused frames, the block kernel's plans)"
  within 60 python -m warp_obs.bench.fps_tune --device cuda --cloud fused --budget 25 2>&1 | tee -a "$OUT/bench.log"
  if command -v ncu >/dev/null; then
    step "ncu: the block FPS kernel, 500 fused frames, 4,096 steps"
    within 120 ncu --profile-from-start off --section SpeedOfLight --section WarpStateStats --section Occupancy \
      --section LaunchStats --section InstructionStats \
      --metrics "regex:smsp__average_warps_issue_stalled_.*_per_issue_active\.ratio" -k "regex:fps_coop" \
      python -m warp_obs.bench.profile_cuda --fps-only 500 4096 >"$OUT/ncu_fps500.txt" 2>&1
    grep -iE "fps_coop|Duration|Throughput|stalled|Warp Cycles|Registers|Occupancy|Executed Instructions|ERR" \
      "$OUT/ncu_fps500.txt" | cut -c1-160 | head -60
  fi
  ;;
fps)
  # a short lease, the issue's goals first: what changed, tested on CUDA; fuse + crop (its row
  # split swept) and its host work; the online step; random sampling; the 500-frame FPS beside
  # torch_cluster (built in the background meanwhile); then the tuning: the online cloud's
  # sweep (block against warp picker), the rounds kernel under ncu, one fused frame and 8
  start_torch_cluster
  step "pytest on CUDA (views, streams and graphs, FPS plans, random sampling)"
  pytest_cuda 90 15 tests/test_views.py tests/test_cuda_streams.py tests/test_fps_plans.py \
    tests/test_downsample.py tests/test_replay.py tests/test_pointcloud.py tests/test_plans.py
  step "bench fused (pixels a thread swept), host_overhead (replayed calls against full ones)"
  bench_fuse 45 20
  step "bench online"
  within 60 python -m warp_obs.bench.online --device cuda 2>&1 | tee -a "$OUT/bench.log"
  step "bench random sampling (one launch a sample)"
  within 30 python -m warp_obs.bench.downsample --device cuda --only random 2>&1 | tee -a "$OUT/bench.log"
  step "bench FPS, 500 fused frames (torch FPS, torch_cluster)"
  tail -2 "$OUT/torch_cluster_build.log" 2>/dev/null | tee -a "$OUT/summary.txt"
  within 70 python -m warp_obs.bench.downsample --device cuda --only fps 2>&1 | tee -a "$OUT/bench.log"
  step "bench fps_tune (the online cloud)"
  within 40 python -m warp_obs.bench.fps_tune --device cuda --clouds 1 --points 172800 --budget 14 2>&1 | tee -a "$OUT/bench.log"
  ncu_rounds
  if command -v cuobjdump >/dev/null; then
    # registers, stack and spills of the FPS kernels as compiled (the kernel cache's cubins)
    find "${WARP_CACHE_PATH:-$HOME/.cache/warp}" -name "*.cubin" \( -path "*fps_rounds*" -o -path "*fps_grid*" -o -path "*fps_warp*" \) |
      while read -r f; do echo "$f"; cuobjdump --dump-resource-usage "$f" 2>&1 | grep -E "Function|REG" | head -24; done \
      >"$OUT/resource_usage.txt"
    grep -c REG "$OUT/resource_usage.txt" | sed 's/^/resource usage lines: /'
  fi
  step "bench fps_tune (one fused frame, then 8)"
  within 25 python -m warp_obs.bench.fps_tune --device cuda --clouds 1 --points 61200 --budget 6 2>&1 | tee -a "$OUT/bench.log"
  within 25 python -m warp_obs.bench.fps_tune --device cuda --clouds 8 --budget 6 2>&1 | tee -a "$OUT/bench.log"
  ;;
nvdec)
  # a short lease after `fps` on the same machine (Warp installed there): NVDEC alone. Carry
  # .gpu-extra/warp-clang.so.xz too: the CPU-decoding side of the comparison runs Warp on the CPU
  cpu_backend
  # session 10: NVDEC opens and is exact, but six streams from one context gave 441 episode
  # frames/s against 1,330-2,812 a stream alone: the probes first (opening apart from decoding,
  # six streams in threads and in processes; then NVIDIA's own binding, PyNvVideoCodec, the
  # same way), then the job, then the tests
  step "NVDEC probe (open time apart, six streams in threads and in processes)"
  within 75 python -m warp_obs.bench.nvdec_probe 2>&1 | grep -v Deprecation | tee "$OUT/nvdec.log"
  if [[ -f .gpu-extra/pynvc.tar.xz && ! -d /tmp/site/PyNvVideoCodec ]]; then
    tar -C /tmp/site -xJf .gpu-extra/pynvc.tar.xz
  fi
  step "PyNvVideoCodec probe (the same streams, NVIDIA's binding)"
  within 75 python -m warp_obs.bench.pynvc_probe 2>&1 | grep -v Deprecation | tee "$OUT/pynvc.log"
  step "bench e2e (1000 frames: NVDEC, CPU decoding)"
  within 150 python -m warp_obs.bench.e2e --device cuda --frames 1000 --data /tmp/e2e --decoders ${DECODERS:-nvdec cpu} 2>&1 | tee -a "$OUT/bench.log"
  step "pytest: NVDEC against CPU decoding (both ways of waiting for FFmpeg's copy)"
  within 90 python -m pytest -q -p no:cacheprovider tests/test_nvdec.py 2>&1 | tee "$OUT/pytest_video.log" | tail -15
  step "NVDEC in torch's context (no Warp: PyAV, torch and CuPy only)"
  within 40 python bench/nvdec_context.py 2>&1 | grep -v Deprecation | tee "$OUT/nvdec_context.log"
  ;;
video)
  cpu_backend
  python -c "import warp as wp; wp.init(); print('warp cpu backend:', wp.is_cpu_available())" | tee -a "$OUT/summary.txt"
  step "NVDEC in torch's context (no Warp: PyAV, torch and CuPy only)"
  within 60 python bench/nvdec_context.py 2>&1 | grep -v Deprecation | tee "$OUT/nvdec_context.log"
  step "pytest: NVDEC, video, offline, CPU==CUDA"
  within 200 python -m pytest -q -p no:cacheprovider tests/test_nvdec.py tests/test_video.py tests/test_offline.py \
    tests/test_seed_parity.py tests/test_color_kernels.py tests/test_fps_plans.py -k "not every_pair" \
    tests/test_downsample.py::test_fps_same_indices_on_cpu_and_cuda \
    tests/test_downsample.py::test_cpu_and_cuda_draw_the_same_random_sample \
    2>&1 | tee "$OUT/pytest_video.log" | tail -25
  step "bench e2e"
  within 220 python -m warp_obs.bench.e2e --device cuda --frames 1000 --data /tmp/e2e --decoders cpu nvdec 2>&1 | tee -a "$OUT/bench.log"
  step "NVDEC probe"
  within 120 python -m warp_obs.bench.nvdec_probe 2>&1 | tee "$OUT/nvdec.log"
  ;;
esac
step "done"
