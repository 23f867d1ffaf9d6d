#!/usr/bin/env bash
# Whole-process decode benchmark: runs `p2v decode --json` to a mesh file several times and
# prints the stage table of the fastest run, the whole process's wall time (process start and
# exit included) and its peak memory, with the machine and its load, for any mesh or token file.
#
#   benches/decode_stages.sh igea.ply                      # pivot-512 of a shared mesh
#   benches/decode_stages.sh igea.ply pyramid-512-paper    # another preset
#   benches/decode_stages.sh igea.ply pivot-1024 5         # 5 runs (default 3)
#   benches/decode_stages.sh tokens.p2v                    # a token file as it is
#
# A mesh (a path, or a name in $P2V_MESHES, default /work/shared/meshes) is encoded once per
# preset into $P2V_BENCH_DIR (default target/decode-bench); `pivot-R` for R beyond the named
# presets is `--res R`. P2V (default target/release/p2v) is the binary under test,
# P2V_THREADS its --threads, P2V_OUTPUT the mesh's extension (default ply), P2V_DECODE_ARGS more
# decode flags (`--topology` adds its stage). Times are best of the runs: on a shared machine,
# the least disturbed one.
set -euo pipefail
cd "$(dirname "$0")/.."
input=${1:?usage: benches/decode_stages.sh MESH|TOKENS.p2v [PRESET] [RUNS]}
preset=${2:-pivot-512}
runs=${3:-3}
p2v=${P2V:-target/release/p2v}
dir=${P2V_BENCH_DIR:-target/decode-bench}
mkdir -p "$dir"
threads=()
if [[ -n ${P2V_THREADS:-} ]]; then threads=(--threads "$P2V_THREADS"); fi
read -r -a extra <<<"${P2V_DECODE_ARGS:-}"

if [[ $input == *.p2v ]]; then
  tokens=$input
else
  mesh=$input
  [[ -f $mesh ]] || mesh=${P2V_MESHES:-/work/shared/meshes}/$input
  tokens=$dir/$(basename "${mesh%.*}").$preset.p2v
  if [[ ! -f $tokens ]]; then
    case $preset in
      pivot-256 | pivot-512 | pyramid-*) how=(--preset "$preset") ;;
      pivot-*) how=(--res "${preset#pivot-}") ;;
      *) how=(--preset "$preset") ;;
    esac
    "$p2v" encode "$mesh" -o "$tokens" "${how[@]}" --quiet
  fi
fi
out=$dir/decoded.${P2V_OUTPUT:-ply}

echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "load before: $(cut -d' ' -f1-3 /proc/loadavg)"
for ((i = 0; i < runs; i++)); do
  /usr/bin/time -f '%e %M' -o "$dir/time.$i" \
    "$p2v" "${threads[@]}" decode "$tokens" -o "$out" --device cpu --json "${extra[@]}" \
    >"$dir/report.$i.json"
done
echo "load after:  $(cut -d' ' -f1-3 /proc/loadavg)"

python3 - "$dir" "$runs" "$tokens" <<'EOF'
import json, sys
dir, runs, tokens = sys.argv[1], int(sys.argv[2]), sys.argv[3]
rows = []
for i in range(runs):
    wall, kb = open(f"{dir}/time.{i}").read().split()[-2:]
    report = json.load(open(f"{dir}/report.{i}.json"))
    rows.append((float(wall), int(kb), report))
wall, kb, best = min(rows, key=lambda r: r[0])
times = best["timings"]
print(f"{tokens}: {best['tokens']} tokens, decode res {best['decode_res']}, "
      f"{best['mesh']['triangles']} triangles")
print(f"| stage | s (best run) | min over {runs} runs |")
print("|---|---:|---:|")
for stage, s in times.items():
    if stage not in ("device", "total"):
        low = min(r[2]["timings"][stage] for r in rows)
        print(f"| {stage} | {s:.3f} | {low:.3f} |")
print(f"| stages, total | {times['total']:.3f} | {min(r[2]['timings']['total'] for r in rows):.3f} |")
print(f"| whole process | {wall:.3f} | {min(r[0] for r in rows):.3f} |")
print(f"peak memory: {kb / 1024:.0f} MiB (best run), {max(r[1] for r in rows) / 1024:.0f} MiB (most)")
EOF
