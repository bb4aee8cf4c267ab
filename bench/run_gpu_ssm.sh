#!/usr/bin/env bash
# The selective-scan checks and benchmarks for one GPU session (see BENCHMARKS.md):
# compiled kernel tests, a tiling sweep of the fused kernel, then the full table.
# Usage on the GPU machine, from the repository root: bash bench/run_gpu_ssm.sh OUT_DIR [PHASES]
# PHASES: any of tests (kernel and portable), kernel_tests, tune, split, table (default: tests tune split table).
# split: the kernel's forward+backward at bev65k traced per kernel, with XLA's command buffers off (on, the
# trace shows one event for the whole buffer).
set -uo pipefail
out=${1:?usage: run_gpu_ssm.sh OUT_DIR [PHASES]}
phases=${2:-"tests tune split table"}
mkdir -p "$out"
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
python3 -c 'import jax; print("jax", jax.__version__, jax.devices())'
for phase in $phases; do
  case $phase in
    tests)
      timeout 420 python3 -m pytest -x -q -p no:cacheprovider tests/ssc/test_ssm_pallas.py tests/ssc/test_ssm.py 2>&1 | tee "$out/gpu_tests.log" | tail -n 15 ;;
    kernel_tests)
      timeout 300 python3 -m pytest -x -q -p no:cacheprovider tests/ssc/test_ssm_pallas.py 2>&1 | tee "$out/gpu_kernel_tests.log" | tail -n 5 ;;
    tune)
      python3 bench/ssm_bench.py --cases bev65k --json "$out/ssm_tune.json" --variants \
        full chunked4096 pallas pallas_first pallas_c128 pallas_c512 pallas_s2 pallas_s8 pallas_bd32 pallas_bd128 \
        pallas_w1 pallas_w4 pallas_bd32_w1 pallas_bd128_w4 pallas_seqcarry pallas_assoccarry pallas_g64_w2 pallas_g32_w2 pallas_g16_w1 \
        2>&1 | tee "$out/ssm_tune.md" ;;
    split)
      XLA_FLAGS=--xla_gpu_enable_command_buffer= python3 bench/ssm_bench.py --cases bev65k --profile 12 \
        --json "$out/ssm_split.json" --variants pallas pallas_seqcarry pallas_assoccarry pallas_g64_w2 pallas_g16_w1 2>&1 | tee "$out/ssm_split.md" ;;
    table)
      python3 bench/ssm_bench.py --max-seconds 5 --json "$out/ssm_gpu.json" --variants \
        sequential full chunked1024 chunked4096 pallas pallas_seqcarry pallas_assoccarry 2>&1 | tee "$out/ssm_gpu.md" ;;
  esac
done
