#!/usr/bin/env bash
# Builds the device benchmarks (benches/devices.rs) and prints the decoder's CPU and GPU times
# side by side, stage by stage, at 256, 512 and 1024 on igea.ply, for whatever Vulkan adapter is
# present: a discrete GPU if there is one, else lavapipe; none: the CPU alone.
#
#   benches/gpu_vs_cpu.sh                      # all resolutions
#   P2V_BENCH_RES=512 benches/gpu_vs_cpu.sh    # one resolution
#   P2V_ADAPTER=4090 benches/gpu_vs_cpu.sh     # an adapter by (part of) its name
#   P2V_BENCH_MESH=fandisk.obj benches/gpu_vs_cpu.sh
#
# Extra arguments go to criterion (e.g. a filter: `benches/gpu_vs_cpu.sh decode-gpu`). The
# table at the end has the median of the runs; criterion's own estimates are above it and in
# target/criterion.
set -euo pipefail
cd "$(dirname "$0")/.."
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
cargo bench -p p2v-benches --bench devices -- "$@"
