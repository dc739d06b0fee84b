#!/usr/bin/env python3
"""The overhead of the Python package against the `register` binary on the same pair, side by
side in one run: the CLI's wall time per call (process start, checkpoint and file loading
included) against `superreg.Model` loaded once and `Model.register` per call, from float64
C-order arrays and from float32 Fortran-order ones (a conversion), medians of --repeat calls.

    python scripts/python_overhead.py SRC TGT --checkpoint CKPT [--register target/release/register] [--repeat 5]

Needs the superreg package (pip install ./python) and numpy.
"""

import argparse
import json
import statistics
import subprocess
import time

import numpy as np

import superreg


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src")
    ap.add_argument("tgt")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--register", default="target/release/register")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    cli, load, native, converted = [], [], [], []
    for _ in range(args.repeat):
        t = time.perf_counter()
        out = subprocess.run([args.register, args.src, args.tgt, "--checkpoint", args.checkpoint, "--json"],
                             check=True, capture_output=True, text=True).stdout
        cli.append(time.perf_counter() - t)
        t = time.perf_counter()
        model = superreg.Model(args.checkpoint)
        load.append(time.perf_counter() - t)
    src, tgt = superreg.read_cloud(args.src), superreg.read_cloud(args.tgt)
    src32, tgt32 = np.asfortranarray(src.astype(np.float32)), np.asfortranarray(tgt.astype(np.float32))
    for _ in range(args.repeat):
        t = time.perf_counter()
        r = model.register(src, tgt)
        native.append(time.perf_counter() - t)
        t = time.perf_counter()
        model.register(src32, tgt32)
        converted.append(time.perf_counter() - t)
    inner = sum(json.loads(out)["times"].values())
    same = np.abs(np.array(json.loads(out)["transform"]) - r.transform).max()
    m = statistics.median
    print(f"points {len(src)} + {len(tgt)}; the CLI's stages sum to {inner:.3f} s; "
          f"largest difference of the transforms {same:.1e}")
    print(f"CLI register (a process a call)   {m(cli):.3f} s")
    print(f"superreg.Model(...) (once)        {m(load):.3f} s")
    print(f"Model.register, float64 C order   {m(native):.3f} s")
    print(f"Model.register, float32 Fortran   {m(converted):.3f} s")


if __name__ == "__main__":
    main()
