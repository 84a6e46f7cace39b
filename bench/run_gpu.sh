#!/usr/bin/env bash
# On a GPU node with warp-obs installed from a checkout (pip install -e ".[test]"): the tests
# (the CUDA ones among them), then the headline benchmarks, each appending its figures to the
# results file (bench/README.md). Exits with the tests' status.
#
#   bash bench/run_gpu.sh [--results FILE] [--torch-cluster-src DIR]
#
# FILE: bench/results.jsonl by default; DIR: torch_cluster's sdist, for the FPS benchmarks'
# torch_cluster.fps where torch_cluster is not installed. Then render the records with
# python bench/render_results.py (docs/results.md and README.md's table).
set -uo pipefail
cd "$(dirname "$0")/.."
results=bench/results.jsonl
tc=()
while (($#)); do
  case $1 in
    --results) results=$2; shift 2 ;;
    --torch-cluster-src) tc=(--torch-cluster-src "$2"); shift 2 ;;
    *) echo "usage: bash bench/run_gpu.sh [--results FILE] [--torch-cluster-src DIR]" >&2; exit 2 ;;
  esac
done
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
python -m pytest -q tests
tests=$?
data=$(mktemp -d)
trap 'rm -rf "$data"' EXIT
bench() { echo "== python -m warp_obs.bench.$*"; python -m "warp_obs.bench.$@" --record "$results"; }
bench fused --device cuda
bench host_overhead --device cuda
bench downsample --device cuda ${tc[@]+"${tc[@]}"}
bench online --device cuda ${tc[@]+"${tc[@]}"}
bench segmentation --device cuda
bench e2e --device cuda --frames 1000 --data "$data/flat" --decoders cpu nvdec
bench cli_workers --device cuda --data "$data/flat" --source-episode 10 --episodes 48 --at-once 1 auto \
  --decoder cpu mixed
bench h5_write
bench gpu_memory --data "$data/memory"
echo "records appended to $results; render them with: python bench/render_results.py"
exit $tests
