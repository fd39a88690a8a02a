#!/usr/bin/env bash
# One command for the GPU benchmark (benchmarks/bench_gpu.py): the thesis grid and a 100-seed
# robust Monte Carlo, float64 and float32, on JAX's default backend (the GPU when there is one).
#
# Defaults sized for one call of about 8 minutes on one GPU, compile included: --t-stop 10
# (1001 samples: the transient and some steady state, so the rate is a conservative one) and
# --budget 420 s for the four runs (each gets an equal share of what is left; see bench_gpu.py).
# On one core of a shared 2-core CPU the command as it is took about 4.5 minutes (231 s in the
# workers' builds and calls). Estimate for one H100 (not measured: no GPU was at hand): about 4
# minutes. Each run is a fresh process (~10 s), trace + compile (13-17 s on the CPU, say 20-40 s on
# the GPU) and two calls; a GPU call is latency-bound (~3500 small kernels per sample, counted in
# the CPU-compiled program: some 5-10 ms a sample, 5-15 s for 1001 samples). At --t-stop 40 that is
# about 7 minutes, too close to 8: later options win, e.g. benchmarks/bench_gpu.sh --t-stop 40
# --budget 900.
# JSON of every run: $OUT/bench_gpu.json when OUT is set, else ./bench_gpu.json.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${OUT:+$OUT/bench_gpu.json}"
exec "${PYTHON:-python}" "$root/benchmarks/bench_gpu.py" --t-stop 10 --budget 420 \
  --out "${out:-bench_gpu.json}" "$@"
