#!/usr/bin/env bash
# Whole-process benchmark of `p2v encode` or `p2v decode`: runs it with --json several times
# and prints the stage table of the fastest run, the whole process's wall time (process start
# and exit included) and its peak memory, with the machine and its load, for any mesh (or, to
# decode, token file).
#
#   benches/stages.sh encode igea.ply                      # pivot-512 encode of a shared mesh
#   benches/stages.sh encode igea.ply pyramid-512 5        # another preset, 5 runs (default 3)
#   benches/stages.sh decode igea.ply                      # decode of its pivot-512 tokens to .ply
#   benches/stages.sh decode igea.ply pyramid-512-paper    # another preset
#   benches/stages.sh decode tokens.p2v                    # a token file as it is
#
# A mesh is a path, or a name in $P2V_MESHES (default /work/shared/meshes). To decode it, it is
# encoded once per preset into $P2V_BENCH_DIR (default target/stages-bench); `pivot-R` for R
# beyond the named presets is `--res R`. P2V (default target/release/p2v) is the binary under test,
# P2V_THREADS its --threads, P2V_OUTPUT the mesh's extension (default ply), P2V_ARGS more
# flags (`--topology` adds its stage). Times are best of the runs: on a shared machine,
# the least disturbed one.
set -euo pipefail
cd "$(dirname "$0")/.."
usage="usage: benches/stages.sh encode|decode MESH|TOKENS.p2v [PRESET] [RUNS]"
mode=${1:?$usage}
input=${2:?$usage}
preset=${3:-pivot-512}
runs=${4:-3}
[[ $mode == encode || $mode == decode ]] || { echo "$usage" >&2; exit 2; }
[[ -x /usr/bin/time ]] || { echo "needs /usr/bin/time (Debian: apt-get install time)" >&2; exit 2; }
p2v=${P2V:-target/release/p2v}
dir=${P2V_BENCH_DIR:-target/stages-bench}
mkdir -p "$dir"
threads=()
if [[ -n ${P2V_THREADS:-} ]]; then threads=(--threads "$P2V_THREADS"); fi
read -r -a extra <<<"${P2V_ARGS:-}"

case $preset in
  pivot-256 | pivot-512 | pyramid-*) how=(--preset "$preset") ;;
  pivot-*) how=(--res "${preset#pivot-}") ;;
  *) how=(--preset "$preset") ;;
esac
if [[ $input == *.p2v ]]; then
  [[ $mode == decode ]] || { echo "encode takes a mesh, not $input" >&2; exit 2; }
  tokens=$input
else
  mesh=$input
  [[ -f $mesh ]] || mesh=${P2V_MESHES:-/work/shared/meshes}/$input
  tokens=$dir/$(basename "${mesh%.*}").$preset.p2v
  if [[ $mode == decode && ! -f $tokens ]]; then
    "$p2v" encode "$mesh" -o "$tokens" "${how[@]}" --quiet >/dev/null
  fi
fi
if [[ $mode == encode ]]; then
  command=(encode "$mesh" -o "$dir/encoded.p2v" "${how[@]}")
  subject=$mesh
else
  command=(decode "$tokens" -o "$dir/decoded.${P2V_OUTPUT:-ply}" --device cpu)
  subject=$tokens
fi

echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "load before: $(cut -d' ' -f1-3 /proc/loadavg)"
for ((i = 0; i < runs; i++)); do
  /usr/bin/time -f '%e %M' -o "$dir/time.$i" \
    "$p2v" "${threads[@]}" "${command[@]}" --json "${extra[@]}" \
    >"$dir/report.$i.json"
done
echo "load after:  $(cut -d' ' -f1-3 /proc/loadavg)"

python3 - "$dir" "$runs" "$subject" "$mode" <<'EOF'
import json, sys
dir, runs, subject, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
rows = []
for i in range(runs):
    wall, kb = open(f"{dir}/time.{i}").read().split()[-2:]
    report = json.load(open(f"{dir}/report.{i}.json"))
    rows.append((float(wall), int(kb), report))
wall, kb, best = min(rows, key=lambda r: r[0])
times = best["timings"]
if mode == "encode":
    print(f"{subject}: {best['triangles']} triangles, {best['preset']}, {best['tokens']} tokens")
else:
    print(f"{subject}: {best['tokens']} tokens, decode res {best['decode_res']}, "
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
