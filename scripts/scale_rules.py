#!/usr/bin/env python3
"""Compares `register --scale` rules on pairs written by `eval --export-pairs` (the ModelNet
protocol's pairs: clouds already at the training scale), side by side: for each rule, how many
pairs `register` gets right (RRE < 10 deg and RTE < 0.1, the ModelNet and demo criterion), and
the same with every pair's source and target moved apart by a further translation (a crop or a
shift must not change the scale a rule picks), and the pairs in millimetres (x 1000).

    python3 scripts/scale_rules.py --checkpoint runs/demo/best.ckpt DIR [DIR ...] \\
        [--register target/release/register] [--shift 2.0]

Needs numpy only.
"""

import argparse
import json
import math
import os
import subprocess
import tempfile

import numpy as np


def read_ply(path):
    with open(path, "rb") as f:
        n, props = 0, 0
        while True:
            line = f.readline().decode().strip()
            if line.startswith("element vertex"):
                n = int(line.split()[-1])
            elif line.startswith("property"):
                props += 1
            elif line == "end_header":
                break
        return np.frombuffer(f.read(n * props * 4), dtype="<f4").reshape(n, props)[:, :3].astype(np.float64)


def write_ply(path, p):
    pts = np.ascontiguousarray(p, dtype="<f4")
    with open(path, "wb") as f:
        f.write(b"ply\nformat binary_little_endian 1.0\nelement vertex %d\nproperty float x\n"
                b"property float y\nproperty float z\nend_header\n" % len(pts))
        f.write(pts.tobytes())


def errors(est, gt):
    est, gt = np.asarray(est), np.asarray(gt)
    c = (np.trace(gt[:3, :3].T @ est[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c)))), float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--register", default="target/release/register")
    ap.add_argument("--rules", nargs="+", default=["none", "extent", "spacing"])
    ap.add_argument("--shift", type=float, default=2.0, help="the further translation of the target")
    args = ap.parse_args()
    pairs = []
    for d in args.dirs:
        for p in json.load(open(os.path.join(d, "pairs.json"))):
            pairs.append((os.path.join(d, p["src"]), os.path.join(d, p["tgt"]), np.asarray(p["gt"])))
    tmp = tempfile.mkdtemp()
    shift = np.array([args.shift, -0.5 * args.shift, 0.25 * args.shift])
    variants = [("as exported", 1.0, False), (f"target shifted by {args.shift}", 1.0, True),
                ("in millimetres (x 1000)", 1000.0, False)]
    for label, factor, moved in variants:
        ok = {r: 0 for r in args.rules}
        for k, (src, tgt, gt) in enumerate(pairs):
            gt = gt.copy()
            if moved or factor != 1.0:
                s, t = os.path.join(tmp, f"{k}_src.ply"), os.path.join(tmp, f"{k}_tgt.ply")
                write_ply(s, factor * read_ply(src))
                write_ply(t, factor * read_ply(tgt) + (shift if moved else 0.0))
                src, tgt = s, t
                gt[:3, 3] = factor * gt[:3, 3] + (shift if moved else 0.0)
            for r in args.rules:
                out = subprocess.run([args.register, src, tgt, "--checkpoint", args.checkpoint, "--json", "--scale", r],
                                     capture_output=True, text=True, check=True)
                rre, rte = errors(json.loads(out.stdout)["transform"], gt)
                ok[r] += rre < 10.0 and rte < 0.1 * factor
        print(f"{len(pairs)} pairs, {label}: " + ", ".join(f"{r} {n}/{len(pairs)}" for r, n in ok.items()), flush=True)


if __name__ == "__main__":
    main()
