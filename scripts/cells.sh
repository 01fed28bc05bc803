#!/usr/bin/env bash
# The ten simulated cells of docs/results.md: render them and train their databases once (under
# ROOT), then track each with the tmpl found under SRC and write its estimates, measurements and
# `--truth` report under ROOT/out/TAG/CELL/.  Two cells run at a time (JOBS).
#
#   scripts/cells.sh TAG [CELL ...]            # default: all ten
#   SRC=/path/to/other/src scripts/cells.sh base main fl1   # the same cells on another tree
#   python scripts/cells_table.py ROOT/out/TAG              # the table
#
# Cells: main s1 s2 s3 s4 (the bracket, seeds 0-4; main is the README's cell), t5 t5s1 (T-LESS
# obj 05 from ../shared/data/cad, seeds 0, 1), fl0 fl1 fl2 (the flange, seeds 0-2).  Held out
# (nothing chosen on them): s3, s4, t5s1, fl2.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
ROOT=${ROOT:-/tmp/cells}
SRC=${SRC:-$REPO/src}
JOBS=${JOBS:-2}
PY=${PY:-$REPO/.venv/bin/python}
[ -x "$PY" ] || PY=$(command -v python3)
SHARED=${SHARED:-$REPO/../shared}
DISTANCES=0.3,0.37,0.45,0.55,0.67,0.82,1.0
TAG=${1:?usage: scripts/cells.sh TAG [CELL ...]}
shift
CELLS=("$@")
[ ${#CELLS[@]} -gt 0 ] || CELLS=(main s1 s2 s3 s4 t5 t5s1 fl0 fl1 fl2)

part_of() {  # cell -> part name, CAD file, seed, distractors
  case $1 in
    main) echo "bracket cad/bracket.stl 0 cad/flange.stl" ;;
    s[1-4]) echo "bracket cad/bracket.stl ${1#s} cad/flange.stl" ;;
    t5) echo "tless05 $SHARED/data/cad/tless_obj_05.stl 0 cad/bracket.stl,cad/flange.stl" ;;
    t5s1) echo "tless05 $SHARED/data/cad/tless_obj_05.stl 1 cad/bracket.stl,cad/flange.stl" ;;
    fl[0-2]) echo "flange cad/flange.stl ${1#fl} cad/bracket.stl" ;;
    *) echo "unknown cell: $1" >&2; return 2 ;;
  esac
}

for cell in "${CELLS[@]}"; do part_of "$cell" > /dev/null || exit 2; done  # every cell known, before anything is made
mkdir -p "$ROOT/rec" "$ROOT/db" "$ROOT/out/$TAG"
# Renders and databases with the repository's own tmpl (they are the fixed input).
for cell in "${CELLS[@]}"; do
  read -r name cad seed distractors < <(part_of "$cell")
  if [ ! -f "$ROOT/db/$name.h5" ]; then
    PYTHONPATH=$REPO/src "$PY" -m tmpl train "$cad" --distances $DISTANCES -o "$ROOT/db/$name.h5" --no-progress \
      > "$ROOT/db/$name.log" 2>&1
  fi
done
render() {
  local cell=$1 name cad seed distractors
  read -r name cad seed distractors < <(part_of "$cell")
  [ -f "$ROOT/rec/$cell/recording.json" ] && return 0
  PYTHONPATH=$REPO/src "$PY" -m tmpl simulate "$cad" -o "$ROOT/rec/$cell" --distractors "$distractors" \
    --seed "$seed" --no-progress > "$ROOT/rec/$cell.log" 2>&1
}
track() {
  local cell=$1 name cad seed distractors out
  read -r name cad seed distractors < <(part_of "$cell")
  out=$ROOT/out/$TAG/$cell
  mkdir -p "$out"
  PYTHONPATH=$SRC "$PY" -m tmpl track "$ROOT/rec/$cell" --db "$ROOT/db/$name.h5" -o "$out/est.jsonl" \
    --measurements "$out/meas.jsonl" --truth --no-progress > "$out/report.txt" 2>&1 \
    || echo "track $cell failed: see $out/report.txt" >&2
}
export -f part_of render track
export ROOT SRC PY REPO SHARED TAG
printf '%s\n' "${CELLS[@]}" | xargs -P "$JOBS" -I{} bash -c 'render {}'
printf '%s\n' "${CELLS[@]}" | xargs -P "$JOBS" -I{} bash -c 'track {}'
echo "cells: $ROOT/out/$TAG"
