#!/usr/bin/env bash
# Re-measure every table of the README and docs on the current generator, one job at a time.
#
#   scripts/remeasure.sh OUT [STEP ...]      # all steps, or only the named ones (in this order)
#   scripts/remeasure.sh --list              # the steps
#
# Each step writes OUT/<step>/ and appends "step  start  end  wall_s  exit" to OUT/steps.tsv; a
# step whose OUT/<step>/DONE exists is skipped, so a killed run resumes where it stopped. The CPU
# model and the load before each step go to OUT/machine.txt. Run it on a quiet machine (nothing
# else heavy at the same time): the timings it records are the ones the docs quote.
# The last step, `tables`, rewrites the README and docs blocks from the outputs of the others
# (scripts/docs_tables.py), so no number is copied by hand.
set -euo pipefail

REPO="$(cd "$(dirname "$0")/.." && pwd)"
PY="${PYTHON:-$REPO/.venv/bin/python}"
ORCHNET="$(dirname "$PY")/orchnet"
ABL="$PY $REPO/benchmarks/sim_ablation.py"
CAP="--train-config bench-cpu-cap"
SHIPPED="$REPO/src/orchnet/weights/orchnet-quick.pt"

STEPS=(
  targets-quick targets-long targets-paper
  ablation held-out
  sim-quick demo bench bench-cap crop
  loops slam localize
  tables
)

if [[ "${1:-}" == "--list" || $# -lt 1 ]]; then
  printf '%s\n' "${STEPS[@]}"
  [[ $# -lt 1 ]] && { echo "usage: $0 OUT [STEP ...]" >&2; exit 2; }
  exit 0
fi
OUT="$(realpath -m "$1")"
shift
TODO=("$@")
[[ ${#TODO[@]} -eq 0 ]] && TODO=("${STEPS[@]}")
for s in "${TODO[@]}"; do
  [[ " ${STEPS[*]} " == *" $s "* ]] || { echo "error: unknown step '$s' (see $0 --list)" >&2; exit 2; }
done
mkdir -p "$OUT"
Q="$OUT/data/quick"

step_targets-quick() { $ABL --preset quick --fast --azimuth 360 --train 600 $CAP --train-seeds 0,1 --cross summer --only full --out "$1"; }
step_targets-long() { $ABL --preset quick --fast --azimuth 360 --layout 4x100 --train 600 $CAP --cross summer --only full --out "$1"; }
step_targets-paper() { $ABL --preset paper --fast --azimuth 1808 --train 600 $CAP --cross summer --only full --out "$1"; }
# every v3 factor reverted to v2 one at a time, and all of them (two training seeds each)
step_ablation() {
  $ABL --preset quick --fast --azimuth 360 --train 600 $CAP --train-seeds 0,1 \
    --only v2_all,v2_detection,v2_terrain,v2_neighbours,v2_lane_clearance,neighbours_always --out "$1"
}
# Scan Context on orchards no table uses (seeds and layouts never tuned on), both seasons
step_held-out() {
  $ABL --preset quick --fast --azimuth 360 --seed 5 --season autumn --only full --out "$1/quick-seed5"
  $ABL --preset quick --fast --azimuth 360 --seed 7 --layout 6x60 --only full --out "$1/6x60-seed7"
  $ABL --preset quick --fast --azimuth 360 --seed 7 --layout 6x60 --season summer --only full --out "$1/6x60-seed7-summer"
}
step_sim-quick() { "$ORCHNET" simulate --preset quick --season both --seed 0 --out "$Q" --no-progress --overwrite; }
step_demo() { "$ORCHNET" demo --runs "$1/runs" --no-progress; }
step_bench() { "$ORCHNET" bench --preset quick --config bench-cpu --seeds 3 --resnet-seeds 1 --out "$1/bench-quick"; }
step_bench-cap() { "$ORCHNET" bench --preset quick --config bench-cpu-cap --seeds 3 --backbones pointnet --out "$1/bench-quick-cap"; }
# the field of view: 15 m (paper) / 30 m / whole scan, PointNet + ORCHNet and GeM, three seeds
step_crop() { "$PY" "$REPO/scripts/crop_ablation.py" --preset quick --config bench-cpu-cap --seeds 3 --out "$1/crop-ablation"; }
step_loops() {
  local VR="$REPO/scripts/verified_recall.py"
  "$PY" "$VR" register --dataset "$Q/summer" --dump "$1/summer.npz"
  "$PY" "$VR" score --dump "$1/summer.npz" --odometry drift --json "$1/summer.json" --plot "$1/summer_pr.png"
  "$PY" "$VR" register --dataset "$Q/summer" --map "$Q/autumn" --dump "$1/cross.npz"
  "$PY" "$VR" score --dump "$1/cross.npz" --json "$1/cross.json" --plot "$1/cross_pr.png"
}
step_slam() {
  for s in autumn summer; do
    "$ORCHNET" slam --dataset "$Q/$s" --odometry kiss --out "$1/$s" --json > "$1/$s.json"
  done
}
step_localize() {
  "$ORCHNET" localize --map-run "$Q/autumn" --query-run "$Q/summer" --odometry sim --init global --checkpoint "$SHIPPED" \
    --kidnap-at 770 --preset quick --out "$1/cross-sim" --json > "$1/cross-sim.json"
  "$ORCHNET" localize --map-run "$Q/autumn" --query-run "$Q/summer" --odometry kiss --init global --checkpoint "$SHIPPED" \
    --kidnap-at 770 --preset quick --out "$1/cross-kiss" --json > "$1/cross-kiss.json"
}
step_tables() {
  local args=(--targets "$OUT/targets-quick" "$OUT/targets-long" "$OUT/targets-paper")
  "$PY" "$REPO/scripts/docs_tables.py" "${args[@]}"
  [[ -f "$OUT/ablation/DONE" ]] && "$PY" "$REPO/scripts/docs_tables.py" --ablation-v3 "$OUT/targets-quick" "$OUT/ablation"
  [[ -f "$OUT/bench/DONE" ]] && "$PY" "$REPO/scripts/docs_tables.py" --bench "$OUT/bench/bench-quick"
  [[ -f "$OUT/bench-cap/DONE" ]] && "$PY" "$REPO/scripts/docs_tables.py" --bench "$OUT/bench-cap/bench-quick-cap" --block bench-quick-cap
  "$PY" "$REPO/scripts/docs_tables.py"  # the blocks measured on the tiny orchard
}

{
  echo "host: $(hostname)"
  lscpu | grep -E "Model name|^CPU\(s\)" || true
  echo "commit: $(git -C "$REPO" rev-parse --short HEAD 2>/dev/null || echo unknown)"
} > "$OUT/machine.txt"
[[ -f "$OUT/steps.tsv" ]] || printf 'step\tstart\tend\twall_s\texit\n' > "$OUT/steps.tsv"

for s in "${TODO[@]}"; do
  dir="$OUT/$s"
  if [[ -f "$dir/DONE" ]]; then echo "== $s: done before, skipped"; continue; fi
  mkdir -p "$dir"
  echo "$s: load before $(cut -d' ' -f1-3 /proc/loadavg)" >> "$OUT/machine.txt"
  start=$(date -u +%FT%TZ); t0=$(date +%s)
  echo "== $s ($start)"
  set +e
  "step_$s" "$dir" > "$dir/log.txt" 2>&1
  rc=$?
  set -e
  t1=$(date +%s)
  printf '%s\t%s\t%s\t%s\t%s\n' "$s" "$start" "$(date -u +%FT%TZ)" "$((t1 - t0))" "$rc" >> "$OUT/steps.tsv"
  if [[ $rc -ne 0 ]]; then
    echo "error: step $s failed ($rc); see $dir/log.txt" >&2
    exit "$rc"
  fi
  touch "$dir/DONE"
  echo "   $s: $((t1 - t0)) s"
done
