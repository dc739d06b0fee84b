#!/usr/bin/env bash
# The GPU check of a lent machine, in one go, from a build carried there (it needs no network
# and no dataset): stand-in data in the real layouts (`bench --standin`), `bench` at 3DMatch
# and ModelNet size, and STEPS training steps of configs/3dmatch.toml on the stand-in 3DMatch
# release; then one table of step time, inference times and device memory.
#
#   cargo build --release --features wgpu,fusion --bin bench --bin train
#   scripts/gpu-check.sh target/release [OUT_DIR]
#
# Sizes (environment): STEPS (200), REPEAT (20 timed registrations a size), ROOM (the stand-in
# room's side, 3 m: ~40k-point fragments), FRAGMENTS (24 a scene) and TRAIN_SET (one more
# `--set` for train). A check of the script itself on Mesa's software Vulkan driver, whose
# buffers stop at 128 MiB (batch 2 needs a 199 MB one even on the 1 m room):
# STEPS=1 REPEAT=1 ROOM=1 FRAGMENTS=3 TRAIN_SET=training.batch_size=1.
set -euo pipefail
cd "$(dirname "$0")/.."

BIN=${1:-target/release}
OUT_DIR=${2:-$(mktemp -d)}
STEPS=${STEPS:-200}
REPEAT=${REPEAT:-20}
ROOM=${ROOM:-3}
FRAGMENTS=${FRAGMENTS:-24}
# Default: the config's own batch of 2 pairs, set again so that the table says it.
TRAIN_SET=${TRAIN_SET:-training.batch_size=2}
for b in bench train; do
  [ -x "$BIN/$b" ] || { echo "gpu-check: no $BIN/$b (build it first, see the top of $0)" >&2; exit 2; }
done
mkdir -p "$OUT_DIR"
start=$(date +%s)

echo "== stand-in data"
"$BIN/bench" --standin "$OUT_DIR/standin" --standin-room "$ROOM" --standin-fragments "$FRAGMENTS"
scene="$OUT_DIR/standin/3dmatch/test/7-scenes-redkitchen"

# The GPU's own reading of its memory, sampled through the run where the driver's tool exists.
smi_pid=""
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT_DIR/gpu.txt"
  nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 >"$OUT_DIR/smi.csv" &
  smi_pid=$!
fi
stop_smi() { [ -n "$smi_pid" ] && kill "$smi_pid" 2>/dev/null || true; }
trap stop_smi EXIT

echo "== inference: bench at 3DMatch size and at ModelNet size"
"$BIN/bench" configs/3dmatch.toml "$scene/cloud_bin_0.pth" "$scene/cloud_bin_1.pth" --repeat "$REPEAT" --json \
  | tee "$OUT_DIR/bench-3dmatch.json"
"$BIN/bench" configs/modelnet.toml "$OUT_DIR/standin/modelnet/src.ply" "$OUT_DIR/standin/modelnet/tgt.ply" \
  --repeat "$REPEAT" --json | tee "$OUT_DIR/bench-modelnet.json"

echo "== training: $STEPS steps of configs/3dmatch.toml on the stand-in release ($TRAIN_SET)"
"$BIN/train" configs/3dmatch.toml --out "$OUT_DIR/run" --overwrite \
  --set "dataset.root=\"$OUT_DIR/standin/3dmatch\"" --set "training.max_steps=$STEPS" \
  --set training.epochs=100000 --set training.validate_every=100000 --set training.checkpoint_every=100000 \
  --set "$TRAIN_SET" 2>&1 | tee "$OUT_DIR/train.log"
stop_smi

# A number from the pretty-printed JSON of `bench --json` ("key": value).
field() { sed -n "s/^ *\"$2\": *\([0-9.eE+-]*\),\{0,1\}$/\1/p" "$1" | head -n 1; }
ms() { awk -v s="$1" 'BEGIN { if (s == "") print "-"; else printf "%.1f ms", 1000 * s }'; }
# The median step time after the first tenth of the steps (warm-up: kernel compilation, tuning).
step_median=$(grep -o '"seconds":[0-9.eE+-]*' "$OUT_DIR/run/metrics.jsonl" | cut -d: -f2 \
  | awk -v skip=$((STEPS / 10)) 'NR > skip' | sort -g | awk '{ v[NR] = $1 } END { if (NR) print v[int((NR + 1) / 2)] }')
train_peak=$(sed -n 's/.*device memory: high-water mark \([0-9]*\) MiB.*/\1/p' "$OUT_DIR/train.log" | tail -n 1)
smi_peak="-"
if [ -s "${OUT_DIR}/smi.csv" ]; then smi_peak="$(sort -n "$OUT_DIR/smi.csv" | tail -n 1) MiB"; fi
superpoints=$(tr -d ' \n' <"$OUT_DIR/bench-3dmatch.json" | sed -n 's/.*"superpoints":\[\([0-9]*\),\([0-9]*\)\].*/\1 and \2/p')
points=$(tr -d ' \n' <"$OUT_DIR/bench-3dmatch.json" | sed -n 's/.*"points":\[\([0-9]*\),\([0-9]*\)\].*/\1 and \2/p')

{
  echo
  echo "| gpu-check ($(cat "$OUT_DIR/gpu.txt" 2>/dev/null || echo "backend $(grep -o '"backend": *"[a-z]*"' "$OUT_DIR/bench-3dmatch.json" | cut -d'"' -f4)")) | figure |"
  echo "| --- | --- |"
  echo "| training step, configs/3dmatch.toml, $TRAIN_SET (median of steps $((STEPS / 10 + 1))-$STEPS) | $(ms "$step_median") |"
  echo "| inference, 3DMatch-size pair ($points points, $superpoints superpoints) | $(ms "$(field "$OUT_DIR/bench-3dmatch.json" total)") |"
  echo "| inference, ModelNet-size pair | $(ms "$(field "$OUT_DIR/bench-modelnet.json" total)") |"
  echo "| device memory high-water mark, training (burn's pools) | ${train_peak:--} MiB |"
  echo "| device memory high-water mark, 3DMatch inference (burn's pools) | $(field "$OUT_DIR/bench-3dmatch.json" device_peak_mb | cut -d. -f1) MiB |"
  echo "| GPU memory used at most (nvidia-smi, the whole check) | $smi_peak |"
  echo "| the check's wall time | $(($(date +%s) - start)) s |"
} | tee "$OUT_DIR/table.md"
