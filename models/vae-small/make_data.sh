#!/usr/bin/env bash
# Token files of the shipped model's training run: pyramid-512 (budgeted, levels 128/256/512;
# cut into the VAE's 16 macro-blocks per axis they give blocks of stages 8, 16 and 32) of the
# watertight meshes of tests/data/meshes and of closed files of tests/data/corpus (one of each
# geometry, 250 triangles or more). Held out for validation: Duck.glb, plate_holes.STL, round.stl
# and ico4.obj.
# Usage: models/vae-small/make_data.sh OUT_DIR [DATA_DIR]
set -euo pipefail
out=${1:?usage: make_data.sh OUT_DIR [DATA_DIR]}
data=${2:-$(dirname "$0")/../../tests/data}
p2v=${P2V:-cargo run --release -q -p p2v-cli --}
mkdir -p "$out/train" "$out/val"
train="meshes/spot.obj meshes/fandisk.obj meshes/rocker-arm.obj meshes/ADIS16480.STL meshes/igea.ply
  corpus/20mm-xyz-cube.stl corpus/angle_block.STL corpus/box.STL corpus/busted.STL
  corpus/counter.unitsmm.STL corpus/fixed_top.ply corpus/fuze.obj corpus/groups.obj
  corpus/idler_riser.STL corpus/octagonal_pocket.stl corpus/pins.glb corpus/quadknot.obj
  corpus/rabbit.obj corpus/torus.STL"
val="meshes/Duck.glb corpus/plate_holes.STL corpus/round.stl corpus/ico4.obj"
encode() {
  local name
  name=$(basename "$2")
  $p2v encode "$data/$2" -o "$out/$1/${name%%.*}.pyramid-512.p2v" --preset pyramid-512 --quiet --threads 2 >/dev/null
}
for m in $train; do encode train "$m"; done
for m in $val; do encode val "$m"; done
ls -l "$out"/*
