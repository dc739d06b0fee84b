#!/usr/bin/env bash
# Coverage-guided fuzzing of superreg's readers with libFuzzer (libfuzzer-sys and LLVM's
# sanitizer coverage, on the stable toolchain: no nightly, no cargo-fuzz). Each target runs
# under `ulimit -v` 2 GiB, 1 s an input, and no more than 256 MiB allocated beyond the input
# (the binary's LimitedAlloc; inputs are at most 64 KiB, longer seeds are read truncated). A
# crash, a hang or an allocation past the limit is written to fuzz/regressions/<target>/, which
# the stable replay test (crates/geometry/tests/fuzz_replay.rs) reads on every `cargo test`.
#
#   scripts/fuzz.sh                 every reader, 1,000,000 inputs each
#   scripts/fuzz.sh --runs 20000 ply pcd
#   scripts/fuzz.sh --seconds 600   a time budget a target instead
#   scripts/fuzz.sh --seed 7        another random seed (default 1: a run repeats itself)
#   scripts/fuzz.sh --all           the train crate's checkpoint and config parsers too
#                                   (builds burn instrumented: many minutes)
set -euo pipefail
cd "$(dirname "$0")/.."

runs=1000000
seconds=""
seed=1
features=()
targets=()
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) runs="$2"; shift 2 ;;
    --seconds) seconds="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --all) features=(--features train); shift ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    -*) echo "fuzz.sh: unknown option $1" >&2; exit 2 ;;
    *) targets+=("$1"); shift ;;
  esac
done

work=target/fuzz
triple="$(rustc -vV | sed -n 's/^host: //p')"
# What cargo-fuzz passes, less the address sanitizer (safe Rust: a crash is a panic).
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing -Cdebug-assertions -Coverflow-checks"
echo "== building the fuzz binary (target/fuzz)"
# --target keeps the coverage flags off build scripts and proc macros.
cargo build --release --manifest-path fuzz/Cargo.toml --target "$triple" --target-dir "$work/build" "${features[@]}"
unset RUSTFLAGS
bin="$work/build/$triple/release/superreg-fuzz"

echo "== seeds: small files of every variant, and ../shared/data's real files"
rm -rf "$work/seeds"
SUPERREG_FUZZ_SEEDS="$PWD/$work/seeds" cargo test --release -q -p superreg-geometry --test fuzz_replay \
  -- --ignored write_fuzz_seeds >/dev/null
if [ ${#features[@]} -gt 0 ]; then
  SUPERREG_FUZZ_SEEDS="$PWD/$work/seeds" cargo test --release -q -p superreg-train --lib \
    -- --ignored fuzz::tests::write_fuzz_seeds >/dev/null
fi
if [ ${#targets[@]} -eq 0 ]; then
  mapfile -t targets < <(ls "$work/seeds")
fi

budget=(-runs="$runs")
[ -n "$seconds" ] && budget=(-max_total_time="$seconds")
status=0
printf '%-12s %10s %8s %6s %s\n' target inputs seconds edges found
for t in "${targets[@]}"; do
  mkdir -p "$work/corpus/$t" "fuzz/regressions/$t"
  before=$(ls "fuzz/regressions/$t" | wc -l)
  log="$work/$t.log"
  # New corpus entries go to the first folder (kept between runs under target/, not committed).
  if ! (ulimit -v 2097152; SUPERREG_FUZZ_TARGET="$t" "$bin" "${budget[@]}" -seed="$seed" -timeout=1 -rss_limit_mb=2048 \
      -max_len=65536 -len_control=50 -print_final_stats=1 \
      -artifact_prefix="fuzz/regressions/$t/" "$work/corpus/$t" "$work/seeds/$t" "fuzz/regressions/$t") \
      >"$log" 2>&1; then
    status=1
  fi
  found=$(( $(ls "fuzz/regressions/$t" | wc -l) - before ))
  done_line=$(grep -o 'Done [0-9]* runs in [0-9]* second' "$log" | tail -1 || true)
  inputs=$(echo "$done_line" | awk '{print $2}')
  secs=$(echo "$done_line" | awk '{print $5}')
  edges=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | awk '{print $2}')
  printf '%-12s %10s %8s %6s %s\n' "$t" "${inputs:-?}" "${secs:-?}" "${edges:-?}" "$found"
  if [ "$found" -gt 0 ] || [ -z "$done_line" ]; then
    status=1
    echo "  $t: see $log; new inputs in fuzz/regressions/$t/" >&2
    grep -m3 -E 'panicked|ERROR|SUMMARY' "$log" | sed 's/^/  /' >&2 || true
  fi
done
exit $status
