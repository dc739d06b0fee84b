#!/usr/bin/env bash
# Runs .ci/run the way CI does: on a fresh clone of the committed tree, beside the project so
# that ../shared resolves, with CI=true (missing sample data is then a failure).
set -euo pipefail
root="$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
dest="$(dirname "$root")/ci-check"
rm -rf "$dest"
git clone -q "$root" "$dest"
cd "$dest"
CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$dest-target}" CI=true bash .ci/run
