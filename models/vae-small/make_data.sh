#!/usr/bin/env bash
# Token files of the shipped model's training run: the watertight meshes of tests/data/meshes at
# pivot-512, pivot-256 and pivot-128 (cut with 16 blocks per axis they give the blocks of stages
# 32, 16 and 8 of each mesh); Duck.glb is held out for validation.
# Usage: models/vae-small/make_data.sh OUT_DIR [MESHES_DIR]
set -euo pipefail
out=${1:?usage: make_data.sh OUT_DIR [MESHES_DIR]}
meshes=${2:-$(dirname "$0")/../../tests/data/meshes}
p2v=${P2V:-cargo run --release -q -p p2v-cli --}
mkdir -p "$out/train" "$out/val"
for mesh in spot.obj fandisk.obj rocker-arm.obj ADIS16480.STL igea.ply Duck.glb; do
  split=train
  [ "$mesh" = Duck.glb ] && split=val
  for r in 512 256 128; do
    $p2v encode "$meshes/$mesh" -o "$out/$split/${mesh%%.*}.pivot-$r.p2v" --preset pivot-$r --quiet --threads 2 >/dev/null
  done
done
ls -l "$out"/*
