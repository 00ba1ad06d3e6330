#!/usr/bin/env bash
# The real training data of experiments/real-finetune.toml, from the public repositories named in
# README.md: scenes into data-src/ (git-ignored), then dumps into data/ with corrmoe-launch dump.
# Needs git, python3 with numpy and opencv-python-headless, network access to github.com, and a
# corrmoe-launch built with `--features vision` (CORRMOE, default target/release/corrmoe-launch).
# Usage: tools/data/regenerate.sh [scene ...]   (default: all four)
set -euo pipefail
cd "$(dirname "$0")/../.."
SRC="${SRC_CACHE:-data-src/.git-cache}"
CORRMOE="${CORRMOE:-target/release/corrmoe-launch}"
mkdir -p "$SRC" data
# scene  owner/name  commit
SCENES="
fox      NVlabs/instant-ngp              abe236ee00cf90cfca6e36e65c00435d5b21f50a
rooftop  Vincent7140/dataset_perso       3db5ced2dc16cdd1d95f37f84958face30c7f347
coke     akristoffersen/Scene2Mesh       bb684d598e92d051d3b771bd2114a0c6ff7f5115
bird     Michael-Yi-Rong/NeRF-Pytorch    b0c10844b87e7e57b26d023805fc03bdbf3a3c54
"
echo "$SCENES" | while read -r scene repo commit; do
  [ -z "$scene" ] && continue
  [ $# -gt 0 ] && [[ " $* " != *" $scene "* ]] && continue
  gd="$SRC/${repo/\//+}.git"
  [ -d "$gd" ] || git clone --bare "https://github.com/$repo" "$gd"
  git --git-dir "$gd" cat-file -e "$commit^{commit}" 2>/dev/null || git --git-dir "$gd" fetch origin "$commit"
  rm -rf "data-src/$scene"
  python3 tools/data/extract.py "$scene" "$gd" "$commit" data-src
done
# Training scenes (400 pairs each), and the held-out scene that chooses checkpoints (100 pairs).
"$CORRMOE" dump --poses data-src/fox/poses.txt --poses data-src/rooftop/poses.txt \
  --colmap data-src/coke/sparse/0 --pairs 400 --out data/real-train.hdf5
"$CORRMOE" dump --colmap data-src/bird/sparse/0 --pairs 100 --seed 1 --rotation 5,30 --out data/real-val.hdf5
