#!/usr/bin/env bash
# Reruns the measurements of BENCHMARKS.md. One function a section, named in short form, runs
# the commands printed above that section's tables (after one `cargo build --release`) and
# tees its output to $OUT/<section>.txt.
#
#   scripts/benchmarks.sh [--quick] [--list] [--out DIR] [SECTION ...]
#
#   --out DIR   where everything goes ($OUT; default bench-out/ in the repository root)
#   --quick     a short version of every section, to check that the commands still run:
#               1 epoch instead of 7 or 8 (--set training.epochs=1), 10,000 fuzzing inputs a
#               target, one round and fewer repeats of the timings, fewer pairs. Its figures
#               are NOT the documented ones; compare those with a full run only.
#   --list      the sections and their headings in BENCHMARKS.md
#   SECTION     the sections to run (default: every one, in the order of BENCHMARKS.md)
#
# A section whose prerequisites are missing is skipped with a one-line message saying what is
# missing: ../shared/data, the Open3D venv ~/.venv-o3d (set-up in scripts/fpfh_ransac.py), the
# PyTorch peer's venv ~/.venv-torch (../shared/peers/README.md), a GPU or a Vulkan driver, the
# superreg Python package (.venv/bin/python, or SUPERREG_PYTHON). STANFORD_SCANS names a folder
# of the Stanford bunny's range scans (bun000/045/090/180/270/315/top3 .ply); without it the
# bunny's parts are skipped. The exit status is non-zero only when a run failed.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
# The commands name target/release/..., as BENCHMARKS.md prints them.
unset CARGO_TARGET_DIR

SECTIONS=(network_alone fuzz geometry reg_head forward gpu own_scans scale_rule
  confidence map python_pkg training step_vs_torch loading register)
declare -A HEADING=(
  [network_alone]="The network alone on the demo"
  [fuzz]="Fuzzing the readers"
  [geometry]="Geometry kernels"
  [reg_head]="Registration head"
  [forward]="Whole network forward, one pair"
  [gpu]="GPU backends"
  [own_scans]="Your own scans"
  [scale_rule]="The scale rule of object checkpoints"
  [confidence]="The confidence of each checkpoint"
  [map]="Maps from a folder of scans"
  [python_pkg]="Python package against the CLI"
  [training]="Training the demo"
  [step_vs_torch]="A training step against PyTorch"
  [loading]="Data loading"
  [register]="register"
)

usage() { sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; }

QUICK=0
LIST=0
OUT=bench-out
chosen=()
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) QUICK=1; shift ;;
    --list) LIST=1; shift ;;
    --out) [ $# -ge 2 ] || { echo "benchmarks.sh: --out needs a folder" >&2; exit 2; }; OUT="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "benchmarks.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) chosen+=("$1"); shift ;;
  esac
done

if [ "$LIST" = 1 ]; then
  for s in "${SECTIONS[@]}"; do printf '%-14s ## %s\n' "$s" "${HEADING[$s]}"; done
  exit 0
fi
for s in "${chosen[@]}"; do
  [ -n "${HEADING[$s]+x}" ] || { echo "benchmarks.sh: no section '$s' (--list names them)" >&2; exit 2; }
done
[ ${#chosen[@]} -gt 0 ] || chosen=("${SECTIONS[@]}")

mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
export OUT

DATA=../shared/data
O3D="$HOME/.venv-o3d/bin/python"
TORCH="$HOME/.venv-torch/bin/python"
PEER=../shared/peers/torch_model.py
PYPKG="${SUPERREG_PYTHON:-.venv/bin/python}"
STANFORD="${STANFORD_SCANS:-}"
F=../shared/data/3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth
DESK=../shared/data/modelnet/ModelNet40/desk/test/desk_0201.off
SOFA=../shared/data/modelnet/ModelNet10/sofa/test/sofa_0681.off

# Quick figures are not the documented ones: these only shorten the runs.
if [ "$QUICK" = 1 ]; then
  EPOCHS=(--set training.epochs=1)
  QEVAL=(--set dataset.val_shapes=32 --set dataset.test_shapes=32)
  FUZZ=(--runs 10000)
  ROUNDS=1 ROUNDS_SPR=1 ROUNDS_STEP=1 REP3=1 REP5=1 REP20=2 PYREP=2 COPIES=3
  VARIANTS_RGBD=1 VARIANTS_STANFORD=1
  O3D_SEEDS=(--seeds 0)
  STANDIN=(--standin-room 1 --standin-fragments 3)
else
  EPOCHS=() QEVAL=() FUZZ=() O3D_SEEDS=() STANDIN=()
  ROUNDS=5 ROUNDS_SPR=2 ROUNDS_STEP=2 REP3=3 REP5=5 REP20=20 PYREP=5 COPIES=25
  VARIANTS_RGBD=6 VARIANTS_STANFORD=2
fi

# Runs trained in this invocation (a section reuses another's run rather than training again).
DONE="$OUT/.benchmarks-done"
rm -rf "$DONE"
mkdir -p "$DONE" "$OUT/runs"

# --------------------------------------------------------------------------- helpers

x() { printf '+'; printf ' %q' "$@"; printf '\n'; "$@"; }
note() { echo "note: $*"; }
# In a section (a subshell): says what is missing and leaves the section.
skip() { echo "skipped: $*"; exit 0; }

need_data() { [ -d "$DATA" ] || skip "no $DATA (the shared samples)"; }
need_o3d() { [ -x "$O3D" ] || skip "no Open3D venv at ~/.venv-o3d (set-up: scripts/fpfh_ransac.py)"; }
have_o3d() { [ -x "$O3D" ]; }
have_torch() { [ -x "$TORCH" ] && [ -f "$PEER" ]; }
have_stanford() { [ -n "$STANFORD" ] && [ -d "$STANFORD" ]; }

# train_once RUN_DIR CMD...: runs the training command CMD (with --quick's epochs) unless this
# invocation has trained RUN_DIR already. A command without --overwrite gets a fresh folder.
train_once() {
  local dir=$1 tag
  shift
  tag="$DONE/$(echo "$dir" | tr '/' '_')"
  if [ -e "$tag" ]; then
    echo "(reusing $dir, trained earlier in this run)"
    return 0
  fi
  case " $* " in
    *" --overwrite "*) ;;
    *) if [ -e "$dir" ]; then note "removing the earlier $dir"; rm -rf "$dir"; fi ;;
  esac
  x "$@" "${EPOCHS[@]}"
  touch "$tag"
}

once() { # once NAME CMD...: runs CMD once in this invocation
  local tag="$DONE/once-$1"
  shift
  if [ -e "$tag" ]; then return 0; fi
  x "$@"
  touch "$tag"
}

train_demo() { train_once "$OUT/runs/demo" target/release/train configs/demo.toml --out "$OUT/runs/demo" --overwrite; }
train_demo_s1() {
  train_once "$OUT/runs/demo-s1" target/release/train configs/demo.toml --out "$OUT/runs/demo-s1" --overwrite --set seed=1
}

# The 8 ModelNet meshes of ../shared/data as differently named links in a test category (each
# copy sampled and cropped afresh), and one mesh in a training category for train and val.
mesh_folder() {
  local M="$OUT/mn-meshes" f k
  [ -e "$DONE/once-meshes" ] && return 0
  rm -rf "$M"
  mkdir -p "$M/monitor/test" "$M/desk/train" "$M/desk/test"
  for f in "$ROOT"/../shared/data/modelnet/*/*/*/*.off; do
    for k in $(seq -w 1 "$COPIES"); do ln -sf "$f" "$M/monitor/test/$(basename "$f" .off)_$k.off"; done
  done
  ln -sf "$ROOT/../shared/data/modelnet/ModelNet40/desk/train/desk_0001.off" "$M/desk/train/"
  ln -sf "$ROOT/../shared/data/modelnet/ModelNet40/desk/train/desk_0001.off" "$M/desk/test/"
  echo "mesh folder: $M ($(find "$M/monitor/test" -name '*.off' | wc -l) test meshes)"
  touch "$DONE/once-meshes"
}

# configs/demo.toml with the ModelNet meshes as its dataset.
demo_mn_config() {
  awk -v root="$OUT/mn-meshes" '
    /^\[dataset\]/ { print; print "kind = \"modelnet\""; print "source = \"off\"";
                     print "root = \"" root "\""; print "p_keep = 0.7"; skip = 1; next }
    /^\[/ { skip = 0 }
    !skip { print }' configs/demo.toml >"$OUT/demo-mn.toml"
}

# The room's pairs and checkpoint of "Your own scans" (held-out frames 0 and 4).
own_rgbd() {
  once own-rgbd-data "$O3D" scripts/own_scans_data.py "$OUT/own" --kinds rgbd --held-out frame_0 frame_4 \
    --variants "$VARIANTS_RGBD"
  train_once "$OUT/runs/own-rgbd" target/release/train configs/scans.toml --set "dataset.root=$OUT/own/rgbd/scans" \
    --out "$OUT/runs/own-rgbd"
}

# The bunny's pairs and checkpoint of "Your own scans" (held-out bun045, bun315, top3).
own_stanford() {
  once own-stanford-data "$O3D" scripts/own_scans_data.py "$OUT/own" --kinds stanford --stanford "$STANFORD" \
    --held-out bun045 bun315 top3 --variants "$VARIANTS_STANFORD"
  train_once "$OUT/runs/own-stanford" target/release/train configs/scans.toml \
    --set "dataset.root=$OUT/own/stanford/scans" --out "$OUT/runs/own-stanford"
}

# The folders of "Maps from a folder of scans".
maps_prepare() {
  if have_stanford; then
    once maps "$O3D" scripts/map_compare.py prepare "$OUT/maps" --stanford "$STANFORD"
  else
    once maps "$O3D" scripts/map_compare.py prepare "$OUT/maps"
  fi
}

print_confidence() {
  python3 -c 'import json, sys; print(json.dumps(json.load(open(sys.argv[1])).get("confidence"), indent=1))' "$1"
}

# --------------------------------------------------------------------------- sections

network_alone() {
  local run m f
  # The demo before the negative radius moved to 0.14 and the matches took the overlap's
  # weight: the matcher ablation and the upper half of the trials table ran on it.
  local OLD=(--set loss.negative_radius=0.24)
  local OLD_EVAL=(--set 'matcher.weight="correlation"')
  train_demo
  train_demo_s1
  x cargo run --release -p superreg-train --example kept_matches -- "$OUT/runs/demo/best.ckpt" configs/demo.toml val
  train_once "$OUT/runs/old" target/release/train configs/demo.toml --out "$OUT/runs/old" --overwrite "${OLD[@]}"
  train_once "$OUT/runs/old-s1" target/release/train configs/demo.toml --out "$OUT/runs/old-s1" --overwrite \
    "${OLD[@]}" --set seed=1
  train_once "$OUT/runs/bilinear" target/release/train configs/demo.toml --out "$OUT/runs/bilinear" --overwrite \
    "${OLD[@]}" --set 'loss.feature_logits="bilinear"'
  train_once "$OUT/runs/bilinear-s1" target/release/train configs/demo.toml --out "$OUT/runs/bilinear-s1" --overwrite \
    "${OLD[@]}" --set 'loss.feature_logits="bilinear"' --set seed=1
  train_once "$OUT/runs/dual-trained" target/release/train configs/demo.toml --out "$OUT/runs/dual-trained" --overwrite \
    "${OLD[@]}" --set 'matcher.train_kind="dual_softmax"'
  # Recipe trials: their last validation line (epoch 4's for those stopped there) is the
  # table's row; kept_matches gives the correlation's and the overlap's weights side by side.
  train_once "$OUT/runs/tw3" target/release/train configs/demo.toml --out "$OUT/runs/tw3" --overwrite \
    "${OLD[@]}" --set loss.transform_weight=3.0
  train_once "$OUT/runs/fw01" target/release/train configs/demo.toml --out "$OUT/runs/fw01" --overwrite \
    "${OLD[@]}" --set loss.feature_weight=0.1
  train_once "$OUT/runs/e12" target/release/train configs/demo.toml --out "$OUT/runs/e12" --overwrite \
    --set training.epochs=12
  train_once "$OUT/runs/e24" target/release/train configs/demo.toml --out "$OUT/runs/e24" --overwrite \
    --set training.epochs=24
  train_once "$OUT/runs/both" target/release/train configs/demo.toml --out "$OUT/runs/both" --overwrite \
    --set 'loss.feature_directions="both"'
  train_once "$OUT/runs/grid006" target/release/train configs/demo.toml --out "$OUT/runs/grid006" --overwrite \
    --set preprocessing.first_subsampling_dl=0.06
  train_once "$OUT/runs/nope" target/release/train configs/demo.toml --out "$OUT/runs/nope" --overwrite \
    --set 'model.position_encoding="none"'
  for run in old tw3 fw01 demo e12 e24 both grid006 nope; do
    x grep '"val"' "$OUT/runs/$run/metrics.jsonl"
  done
  for run in e12 both grid006; do
    x cargo run --release -p superreg-train --example kept_matches -- "$OUT/runs/$run/best.ckpt" configs/demo.toml val
  done
  for run in old old-s1 bilinear bilinear-s1 dual-trained; do
    for m in global_softmax dual_softmax; do
      for f in top_k ransac; do
        x target/release/eval configs/demo.toml --checkpoint "$OUT/runs/$run/best.ckpt" --split val "${OLD_EVAL[@]}" \
          --set 'register.refine="none"' --matcher "$m" --filter "$f" --out "$OUT/network_alone/$run-$m-$f" "${QEVAL[@]}"
      done
    done
  done
  # With ICP after the network (the demo's pipeline).
  for run in old old-s1; do
    for m in global_softmax dual_softmax; do
      x target/release/eval configs/demo.toml --checkpoint "$OUT/runs/$run/best.ckpt" --split val "${OLD_EVAL[@]}" \
        --matcher "$m" --out "$OUT/network_alone/$run-$m-icp" "${QEVAL[@]}"
    done
  done
}

fuzz() {
  command -v c++ >/dev/null 2>&1 || command -v clang++ >/dev/null 2>&1 || skip "no C++ compiler (libFuzzer needs one)"
  x scripts/fuzz.sh --all "${FUZZ[@]}"
}

# The bench binaries have their repeats built in; --quick runs them as they are.
geometry() { x cargo bench -p superreg-geometry --bench geometry; }
reg_head() { x cargo bench -p superreg-model --bench head; }

forward() {
  local S="$OUT/mn_src.npy" round p
  need_data
  if have_torch; then
    x "$TORCH" "$PEER" --sample "$DESK" "$S"
  else
    note "no PyTorch peer (~/.venv-torch, ../shared/peers/README.md): its columns and the ModelNet-size pair (made by its --sample) are left out"
  fi
  for round in $(seq "$ROUNDS"); do
    echo "== round $round"
    x target/release/bench --config configs/3dmatch.toml "$F" "$F" --repeat "$REP3" --json
    if have_torch; then
      x "$TORCH" "$PEER" --config configs/3dmatch.toml "$F" "$F" --repeat "$REP3" --threads 2 --json
      x target/release/bench --config configs/modelnet.toml "$S" "$S" --repeat "$REP5" --json
      x "$TORCH" "$PEER" --config configs/modelnet.toml "$S" "$S" --repeat "$REP5" --threads 2 --json
    fi
  done
  x cargo bench -p superreg-kernels --bench kernels
  x env KERNELS_N=512 cargo bench -p superreg-kernels --bench kernels
  if grep -qw avx512_bf16 /proc/cpuinfo 2>/dev/null; then
    echo "== f32 and bf16 (the CPU has AVX-512 BF16)"
    for round in $(seq "$ROUNDS_SPR"); do
      for p in f32 bf16; do
        x target/release/bench --config configs/3dmatch.toml "$F" "$F" --repeat "$REP3" --precision "$p" --json
        if have_torch; then
          x target/release/bench --config configs/modelnet.toml "$S" "$S" --repeat "$REP5" --precision "$p" --json
        fi
      done
      if have_torch; then
        x "$TORCH" "$PEER" --config configs/3dmatch.toml "$F" "$F" --repeat "$REP3" --threads 2 --json
        x "$TORCH" "$PEER" --config configs/3dmatch.toml "$F" "$F" --repeat "$REP3" --threads 2 --json --bf16
        x "$TORCH" "$PEER" --config configs/modelnet.toml "$S" "$S" --repeat "$REP5" --threads 2 --json
        x "$TORCH" "$PEER" --config configs/modelnet.toml "$S" "$S" --repeat "$REP5" --threads 2 --json --bf16
      fi
    done
    train_demo
    x target/release/eval configs/demo.toml --checkpoint "$OUT/runs/demo/best.ckpt" --set 'register.refine="none"' \
      --precision f32 --out "$OUT/forward-eval-f32" "${QEVAL[@]}"
    x target/release/eval configs/demo.toml --checkpoint "$OUT/runs/demo/best.ckpt" --set 'register.refine="none"' \
      --precision bf16 --out "$OUT/forward-eval-bf16" "${QEVAL[@]}"
  else
    note "no AVX-512 BF16 on this CPU: the f32 and bf16 table is not rerun (it needs a Sapphire Rapids or later)"
  fi
}

gpu() {
  local gpu=0 vulkan=0 L S n2 n8
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then gpu=1; fi
  if ls /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json >/dev/null 2>&1; then vulkan=1; fi
  [ "$gpu" = 1 ] || [ "$vulkan" = 1 ] ||
    skip "no GPU (nvidia-smi) and no Vulkan driver (apt-get install mesa-vulkan-drivers libvulkan1)"
  x cargo test --profile wgpu-check -p superreg-model -p superreg-kernels -p superreg-train \
    --features superreg-model/wgpu,superreg-train/wgpu \
    --test model --test transfers --test gather --test trainer_transfers --test attention_memory \
    --test reduce -- wgpu_ a_training_step gather_rows reductions_along --nocapture
  x cargo bench --profile wgpu-check -p superreg-kernels --features wgpu --bench gather
  x cargo build --profile wgpu-check -p superreg-cli --features wgpu --bin bench --bin train --bin eval
  if [ "$gpu" = 1 ]; then
    # A GPU: the check at full size, from its own release build (target/release keeps the CPU one).
    x env CARGO_TARGET_DIR=target/gpu cargo build --release --features wgpu,fusion --bin bench --bin train
    if [ "$QUICK" = 1 ]; then
      x env STEPS=5 REPEAT=2 scripts/gpu-check.sh target/gpu/release "$OUT/gpu-check"
    else
      x scripts/gpu-check.sh target/gpu/release "$OUT/gpu-check"
    fi
  else
    x env STEPS=1 REPEAT=1 ROOM=1 FRAGMENTS=3 TRAIN_SET=training.batch_size=1 \
      scripts/gpu-check.sh target/wgpu-check "$OUT/gpu-check"
  fi
  # Kernel launches a training step: every launch logged to a file by cubecl.toml.
  L="$OUT/gpu-launches"
  mkdir -p "$L"
  for S in 2 8; do
    printf '[profiling.logger]\nlevel = "minimal"\nfile = "launches-%s.log"\n' "$S" >"$L/cubecl.toml"
    rm -f "$L/launches-$S.log"
    (cd "$L" && x "$ROOT/target/wgpu-check/train" "$ROOT/configs/demo.toml" --out "$L/run-$S" --overwrite \
      --set training.max_steps=$S --set dataset.val_shapes=2 --set dataset.test_shapes=2)
  done
  if [ -f "$L/launches-2.log" ] && [ -f "$L/launches-8.log" ]; then
    n2=$(wc -l <"$L/launches-2.log")
    n8=$(wc -l <"$L/launches-8.log")
    echo "kernel launches a training step: ($n8 - $n2) / 6 = $(((n8 - n2) / 6))"
  else
    note "cubecl wrote no launch log under $L"
  fi
  # Mixed precision on wgpu (BENCHMARKS.md's CKPT: here the demo run of this invocation).
  train_demo
  x target/wgpu-check/eval configs/demo.toml --checkpoint "$OUT/runs/demo/best.ckpt" --out "$OUT/gpu-eval-f32" "${QEVAL[@]}"
  x target/wgpu-check/eval configs/demo.toml --checkpoint "$OUT/runs/demo/best.ckpt" --set model.precision=\"f16\" \
    --out "$OUT/gpu-eval-f16" "${QEVAL[@]}"
}

own_scans() {
  need_data
  need_o3d
  own_rgbd
  x "$O3D" scripts/own_scans_eval.py "$OUT/own/rgbd" --checkpoint "$OUT/runs/own-rgbd/best.ckpt" --voxel 0.03 0.05
  if have_stanford; then
    own_stanford
    x "$O3D" scripts/own_scans_eval.py "$OUT/own/stanford" --checkpoint "$OUT/runs/own-stanford/best.ckpt" \
      --voxel 0.02 0.04 --relative
  else
    note "STANFORD_SCANS is not set to a folder of the bunny's range scans: the bunny's part is skipped"
  fi
}

scale_rule() {
  need_data
  python3 -c 'import numpy' 2>/dev/null || skip "python3 has no numpy (scripts/scale_rules.py needs it)"
  train_demo
  mesh_folder
  x target/release/eval configs/modelnet.toml --checkpoint "$OUT/runs/demo/best.ckpt" --set 'dataset.source="off"' \
    --set "dataset.root=$OUT/mn-meshes" --out "$OUT/mn-scale-eval" --export-pairs "$OUT/mn-scale-pairs"
  x python3 scripts/scale_rules.py --checkpoint "$OUT/runs/demo/best.ckpt" "$OUT/mn-scale-pairs"
}

confidence() {
  train_demo
  print_confidence "$OUT/runs/demo/summary.json"
  if have_o3d && [ -d "$DATA" ]; then
    if have_stanford; then
      own_stanford
      print_confidence "$OUT/runs/own-stanford/summary.json"
    else
      note "the bunny's row needs STANFORD_SCANS: skipped"
    fi
    own_rgbd
    print_confidence "$OUT/runs/own-rgbd/summary.json"
  else
    note "the scans rows need ~/.venv-o3d and $DATA (their pairs come from scripts/own_scans_data.py): skipped"
  fi
}

map() {
  need_data
  need_o3d
  maps_prepare
  train_once "$OUT/runs/map-rgbd" target/release/train configs/scans.toml --set "dataset.root=$OUT/maps/rgbd/scans" \
    --out "$OUT/runs/map-rgbd" --overwrite
  x "$O3D" scripts/map_compare.py compare "$OUT/maps/rgbd" --checkpoint "$OUT/runs/map-rgbd/best.ckpt" "${O3D_SEEDS[@]}"
  x "$O3D" scripts/map_compare.py compare "$OUT/maps/rgbd-moved" --checkpoint "$OUT/runs/map-rgbd/best.ckpt" "${O3D_SEEDS[@]}"
  if have_stanford; then
    train_once "$OUT/runs/map-stanford" target/release/train configs/scans.toml \
      --set "dataset.root=$OUT/maps/stanford/scans" --out "$OUT/runs/map-stanford" --overwrite
    x "$O3D" scripts/map_compare.py compare "$OUT/maps/stanford" --checkpoint "$OUT/runs/map-stanford/best.ckpt" \
      --voxel 0.003 --rte 0.005 "${O3D_SEEDS[@]}"
  else
    note "STANFORD_SCANS is not set to a folder of the bunny's range scans: the bunny's rows are skipped"
  fi
}

python_pkg() {
  [ -x "$PYPKG" ] && "$PYPKG" -c 'import superreg, numpy' 2>/dev/null ||
    skip "no superreg package at $PYPKG (python3 -m venv .venv && .venv/bin/pip install ./python), or set SUPERREG_PYTHON"
  train_demo
  x target/release/eval configs/demo.toml --checkpoint "$OUT/runs/demo/best.ckpt" --out "$OUT/demo-eval" \
    --export-pairs "$OUT/demo-pairs"
  x "$PYPKG" scripts/python_overhead.py "$OUT/demo-pairs/0005_src.ply" "$OUT/demo-pairs/0005_tgt.ply" \
    --checkpoint "$OUT/runs/demo/best.ckpt" --repeat "$PYREP"
  if [ -d "$DATA" ] && have_o3d; then
    own_rgbd
    x "$PYPKG" scripts/python_overhead.py "$OUT/own/rgbd/held-out/frame_0.ply" "$OUT/own/rgbd/scans/frame_2.ply" \
      --checkpoint "$OUT/runs/own-rgbd/best.ckpt" --repeat "$PYREP"
  else
    note "the room pair needs $DATA and ~/.venv-o3d (its frames and checkpoint are those of own_scans): skipped"
  fi
}

training() {
  train_demo
  train_demo_s1
  x target/release/eval configs/demo.toml --checkpoint "$OUT/runs/demo/best.ckpt" --out "$OUT/demo-eval" \
    --export-pairs "$OUT/demo-pairs" "${QEVAL[@]}"
  x target/release/eval configs/demo.toml --checkpoint "$OUT/runs/demo/best.ckpt" --out "$OUT/demo-eval-topk" \
    --filter top_k "${QEVAL[@]}"
  if have_o3d; then
    x "$O3D" scripts/fpfh_ransac.py "$OUT/demo-pairs" --voxel 0.08 --icp 0.16 --ours "$OUT/demo-eval/pairs.json"
  else
    note "no Open3D venv at ~/.venv-o3d: the Open3D rows are skipped"
  fi
  if [ -d "$DATA" ]; then
    mesh_folder
    demo_mn_config
    x target/release/eval "$OUT/demo-mn.toml" --checkpoint "$OUT/runs/demo/best.ckpt" --out "$OUT/mn-eval" \
      --export-pairs "$OUT/mn-pairs"
    if have_o3d; then
      x "$O3D" scripts/fpfh_ransac.py "$OUT/mn-pairs" --voxel 0.06 0.08 --icp 0.16 --ours "$OUT/mn-eval/pairs.json"
    fi
  else
    note "no $DATA: the ModelNet-mesh pairs are skipped"
  fi
}

step_vs_torch() {
  local round
  need_data
  have_torch || skip "no PyTorch peer (~/.venv-torch and $PEER, set-up in ../shared/peers/README.md)"
  x "$TORCH" "$PEER" --sample "$SOFA" "$OUT/src.npy" --seed 1
  x "$TORCH" "$PEER" --sample "$SOFA" "$OUT/tgt.npy" --seed 2
  # The demo config with its training matcher and filter where the peer reads them.
  sed -e 's/^kind = "dual_softmax"/kind = "global_softmax"/' -e 's/^filter = "ransac"/filter = "top_k"/' \
    configs/demo.toml >"$OUT/demo-train.toml"
  for round in $(seq "$ROUNDS_STEP"); do
    echo "== round $round"
    x target/release/bench --train-step configs/demo.toml "$OUT/src.npy" "$OUT/tgt.npy" --repeat "$REP20" --json
    x "$TORCH" "$PEER" --config "$OUT/demo-train.toml" "$OUT/src.npy" "$OUT/tgt.npy" --train-step --repeat "$REP20" \
      --threads 2 --json
  done
  x target/release/bench --train-step configs/3dmatch.toml "$F" "$F" --repeat "$REP3" --json
  x "$TORCH" "$PEER" --config configs/3dmatch.toml "$F" "$F" --train-step --repeat "$REP3" --threads 2 --json
}

loading() {
  need_data
  x cargo bench -p superreg-train --bench loading
}

register() {
  local timer=() i runs_m=3 runs_f=2
  need_data
  [ "$QUICK" = 1 ] && runs_m=1 runs_f=1
  if [ -x /usr/bin/time ]; then timer=(/usr/bin/time -v); else note "no /usr/bin/time: wall times only from register's own stage times"; fi
  x target/release/bench --standin "$OUT/standin" "${STANDIN[@]}"
  mesh_folder
  train_once "$OUT/runs/modelnet-1step" target/release/train configs/modelnet.toml --out "$OUT/runs/modelnet-1step" \
    --overwrite --set 'dataset.source="off"' --set "dataset.root=$OUT/mn-meshes" --set training.max_steps=1
  train_once "$OUT/runs/3dmatch-1step" target/release/train configs/3dmatch.toml --out "$OUT/runs/3dmatch-1step" \
    --overwrite --set "dataset.root=$OUT/standin/3dmatch" --set training.max_steps=1
  for i in $(seq "$runs_m"); do
    x "${timer[@]}" target/release/register "$DESK" "$DESK" --checkpoint "$OUT/runs/modelnet-1step/best.ckpt"
  done
  for i in $(seq "$runs_f"); do
    x "${timer[@]}" target/release/register "$F" "$F" --checkpoint "$OUT/runs/3dmatch-1step/best.ckpt"
  done
}

# --------------------------------------------------------------------------- main

for s in "${SECTIONS[@]}"; do
  declare -F "$s" >/dev/null || { echo "benchmarks.sh: section $s has no function" >&2; exit 2; }
done

echo "== cargo build --release"
cargo build --release

failed=()
skipped=()
for s in "${chosen[@]}"; do
  echo "== $s: ${HEADING[$s]} -> $OUT/$s.txt"
  set +e
  (set -e; "$s") 2>&1 | tee "$OUT/$s.txt"
  rc=${PIPESTATUS[0]}
  set -e
  if [ "$rc" != 0 ]; then
    echo "== $s FAILED (exit $rc)"
    failed+=("$s")
  elif grep -q '^skipped: ' "$OUT/$s.txt"; then
    skipped+=("$s")
  fi
done

[ "$QUICK" = 1 ] && echo "(--quick: these figures are not the documented ones)"
[ ${#skipped[@]} -eq 0 ] || echo "skipped: ${skipped[*]}"
if [ ${#failed[@]} -gt 0 ]; then
  echo "failed: ${failed[*]}"
  exit 1
fi
echo "done: $OUT"
