#!/usr/bin/env python3
"""`p2v watertight` next to mesh2sdf (github.com/wang-ps/mesh2sdf) on the same meshes.

For each mesh: `p2v watertight FILE -o OUT --res 256`, and mesh2sdf as its README's example
(example/test.py) does it, at size 256: normalize into [-0.9, 0.9]^3,
`mesh2sdf.compute(vertices, faces, 256, fix=True, level=2/256)`, marching cubes of the SDF at 0
(skimage), and the example's rescale back into the input's frame. Each run is its own process
under `/usr/bin/time`, so time and peak memory cover reading and writing for both; then
`p2v eval INPUT OUTPUT --json` measures both outputs against the input the same way.

Needs: python3 with mesh2sdf, trimesh and scikit-image (`pip install mesh2sdf trimesh
scikit-image`), GNU time at /usr/bin/time, and a built `p2v` (`cargo build --release -p p2v-cli`).

Usage: benches/watertight_vs_mesh2sdf.py [--p2v PATH] [--res N] [--out DIR] [FILE ...]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_FILES = [
    "tests/data/meshes/teapot.obj",
    "tests/data/corpus/capsule.obj",
    "tests/data/corpus/busted.STL",
    "tests/data/corpus/counter.unitsmm.STL",
]


def mesh2sdf_one(src, dst, size):
    """The README example of mesh2sdf (example/test.py) with `size` for 128."""
    import mesh2sdf
    import numpy as np
    import skimage.measure
    import trimesh

    mesh = trimesh.load(src, force="mesh")
    mesh_scale = 0.9
    vertices = mesh.vertices
    bbmin = vertices.min(0)
    bbmax = vertices.max(0)
    center = (bbmin + bbmax) * 0.5
    scale = 2.0 * mesh_scale / (bbmax - bbmin).max()
    vertices = (vertices - center) * scale
    sdf = mesh2sdf.compute(vertices, mesh.faces, size, fix=True, level=2 / size)
    v, f, _, _ = skimage.measure.marching_cubes(sdf, level=0)
    v = v * (2.0 / size) - 1.0
    v = v / scale + center
    trimesh.Trimesh(vertices=v, faces=f).export(dst)


def timed(cmd):
    """Runs `cmd` under GNU time: (wall seconds, peak RSS in MiB)."""
    with tempfile.NamedTemporaryFile("r", suffix=".time") as report:
        subprocess.run(
            ["/usr/bin/time", "-f", "%e %M", "-o", report.name, *cmd],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wall, kib = report.read().split()
    return float(wall), int(kib) / 1024.0


def distance(p2v, reference, candidate):
    """p2s mean (x1e3, the reference's normalized frame) and F-scores of `p2v eval`."""
    out = subprocess.run(
        [p2v, "eval", reference, candidate, "--json", "-q"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    metrics = json.loads(out)["metrics"]
    f = {s["tau"]: s["f"] for s in metrics["fscores"]}
    return metrics["p2s_mean_e3"], f.get(0.005), f.get(0.01)


def main():
    if len(sys.argv) == 5 and sys.argv[1] == "--mesh2sdf-one":
        mesh2sdf_one(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--p2v", default=os.path.join(ROOT, "target/release/p2v"))
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--out", default=tempfile.mkdtemp(prefix="wt_vs_m2s."))
    ap.add_argument("files", nargs="*", default=[os.path.join(ROOT, f) for f in DEFAULT_FILES])
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    print("| file | tool | time (s) | peak (MiB) | p2s mean (x1e3) | F@0.005 | F@0.01 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    speedups = []
    for src in args.files:
        stem = os.path.splitext(os.path.basename(src))[0]
        p2v_out = os.path.join(args.out, f"{stem}.p2v.ply")
        m2s_out = os.path.join(args.out, f"{stem}.mesh2sdf.ply")
        runs = {
            "p2v watertight": [args.p2v, "watertight", src, "-o", p2v_out,
                               "--res", str(args.res), "-q"],
            "mesh2sdf": [sys.executable, os.path.abspath(__file__), "--mesh2sdf-one",
                         src, m2s_out, str(args.res)],
        }
        walls = {}
        for tool, cmd in runs.items():
            wall, peak = timed(cmd)
            walls[tool] = wall
            out = p2v_out if tool == "p2v watertight" else m2s_out
            p2s, f005, f01 = distance(args.p2v, src, out)
            print(f"| {os.path.basename(src)} | {tool} | {wall:.2f} | {peak:.0f} | "
                  f"{p2s:.3f} | {f005:.4f} | {f01:.4f} |", flush=True)
        speedups.append((os.path.basename(src),
                         walls["mesh2sdf"] / max(walls["p2v watertight"], 1e-3)))
    print()
    for name, s in speedups:
        print(f"{name}: p2v watertight {s:.0f}x faster than mesh2sdf")


if __name__ == "__main__":
    main()
