#!/usr/bin/env bash
# The real training data of experiments/real-finetune.toml, from the public repositories named in
# README.md: scenes into data-src/ (git-ignored), then dumps into data/ with corrmoe-launch dump.
# Needs git, python3 with numpy and opencv-python-headless, and a corrmoe-launch built with
# `--features vision` (CORRMOE, default target/release/corrmoe-launch).
# Repositories come from SRC_CACHE (default data-src/.git-cache), one git dir per repository:
# <owner>+<name>.git, or <owner>+<name>/repo (bare, or a clone with its .git). One that is not
# there is cloned (bare) from github.com into SRC_CACHE/<owner>+<name>.git.
# Usage: tools/data/regenerate.sh [scene ...]   (default: every training and held-out scene, then
#   both dumps; `--eval`: the evaluation scenes, then their dumps data/eval-*.hdf5)
set -euo pipefail
cd "$(dirname "$0")/../.."
SRC="${SRC_CACHE:-data-src/.git-cache}"
CORRMOE="${CORRMOE:-target/release/corrmoe-launch}"
PYTHON="${PYTHON:-python3}"
mkdir -p "$SRC" data
# scene  owner/name  commit
SCENES="
fox       NVlabs/instant-ngp                abe236ee00cf90cfca6e36e65c00435d5b21f50a
rooftop   Vincent7140/dataset_perso         3db5ced2dc16cdd1d95f37f84958face30c7f347
coke      akristoffersen/Scene2Mesh         bb684d598e92d051d3b771bd2114a0c6ff7f5115
gum       akristoffersen/Scene2Mesh         bb684d598e92d051d3b771bd2114a0c6ff7f5115
fruit     tusharparimi/fruit-NeRF           236cb0105d687745f7a13f454679346a64ac47d6
mouse     Myhan1023/mouse-3d-reconstruction 7b95efcf8568f983cdafcc0cbf6127bd73c5dbe4
can       YhuoyuH/NeRF-Database             83b34224ffb43e34e48db8137b3f95f8e7059cc3
juicebox  Scodive/Data                      4495a8acc3893532bf724c6b2b9945cb5beb9ae1
plant     lvllvl/NeRF                       3b6aec04f821cc5686fc40174aebfed7d182fcb9
lockers   mamechun/gs_data                  57e50c56a1e601e468e012e0814187e5f698825b
bird      Michael-Yi-Rong/NeRF-Pytorch      b0c10844b87e7e57b26d023805fc03bdbf3a3c54
"
# Evaluation only: never trained on, never used for a choice.
EVAL_SCENES="
fountain  openMVG/SfM_quality_evaluation    348a981ef51112e9848acfb20004f4ed6fbc6ce3
herzjesu  openMVG/SfM_quality_evaluation    348a981ef51112e9848acfb20004f4ed6fbc6ce3
castle    openMVG/SfM_quality_evaluation    348a981ef51112e9848acfb20004f4ed6fbc6ce3
entry     openMVG/SfM_quality_evaluation    348a981ef51112e9848acfb20004f4ed6fbc6ce3
dino      2lambda123/VisualHull             deca8bdde2eafe79c96505d77ca388911489eb4d
scannet   magicleap/SuperGluePretrainedNetwork ddcf11f42e7e0732a0c4607648f9448ea8d73590
"
EVAL=0
[ "${1:-}" = --eval ] && { EVAL=1; SCENES=$EVAL_SCENES; shift; }

# The git dir of owner/name in SRC, cloned there if absent.
git_dir() {
  local key=${1/\//+} d
  for d in "$SRC/$key.git" "$SRC/$key/repo/.git" "$SRC/$key/repo"; do
    if git --git-dir "$d" rev-parse --git-dir >/dev/null 2>&1; then
      echo "$d"
      return
    fi
  done
  git clone --quiet --bare "https://github.com/$1" "$SRC/$key.git" >&2
  echo "$SRC/$key.git"
}

echo "$SCENES" | while read -r scene repo commit; do
  [ -z "$scene" ] && continue
  [ $# -gt 0 ] && [[ " $* " != *" $scene "* ]] && continue
  gd=$(git_dir "$repo")
  git --git-dir "$gd" cat-file -e "$commit^{commit}" 2>/dev/null || git --git-dir "$gd" fetch origin "$commit"
  rm -rf "data-src/$scene"
  "$PYTHON" tools/data/extract.py "$scene" "$gd" "$commit" data-src
done
[ $# -gt 0 ] && exit 0
if [ $EVAL = 1 ]; then
  # Strecha's four scenes and Middlebury's dino, every pair 5-30 degrees apart (as the temple's
  # and bird's pairs), and SuperGlue's ScanNet sample, its 15 listed pairs as they stand.
  # shellcheck disable=SC2046 # the scene folders have no spaces
  "$CORRMOE" dump $(for s in fountain herzjesu castle entry; do echo --poses "data-src/$s/poses.txt"; done) \
    --rotation 5,30 --out data/eval-strecha.hdf5
  "$CORRMOE" dump --poses data-src/dino/poses.txt --rotation 5,30 --out data/eval-dino.hdf5
  # shellcheck disable=SC2046
  "$CORRMOE" dump $(for d in data-src/scannet/pair-*; do echo --poses "$d/poses.txt"; done) \
    --rotation 0,180 --pairs 1 --out data/eval-scannet.hdf5
  exit 0
fi
# Training scenes (at most 400 pairs each), and the held-out scene that chooses checkpoints
# (100 pairs, relative rotation 5-30 degrees as the temple test pairs).
poses() { for s in "$@"; do echo --poses "data-src/$s/poses.txt"; done; }
colmap() { for s in "$@"; do echo --colmap "data-src/$s/sparse/0"; done; }
# shellcheck disable=SC2046 # the scene folders have no spaces
"$CORRMOE" dump $(poses fox rooftop gum fruit juicebox plant) $(colmap coke mouse can lockers) \
  --pairs 400 --out data/real-train.hdf5
"$CORRMOE" dump --colmap data-src/bird/sparse/0 --pairs 100 --seed 1 --rotation 5,30 --out data/real-val.hdf5
