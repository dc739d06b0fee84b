#!/usr/bin/env python3
"""Calibrates `register`'s confidence: registers pairs with known ground truth and reports how
well each figure of `register --json` (the confidence and the evidence behind it, the mean
weight, ICP's fitness, the predicted overlap) separates successes from failures (AUROC), and
how many of each fall below the `likely wrong` line.

    python3 scripts/confidence.py run DIR --checkpoint CKPT --name NAME --rre 10 --rte 0.1 \\
        [--rte-relative] [--register target/release/register] [--args "--refine icp"] OUT.jsonl
    python3 scripts/confidence.py report OUT.jsonl [OUT.jsonl ...] [--line 0.5]
    python3 scripts/confidence.py fit OUT.jsonl [OUT.jsonl ...] --sets demo_val objects rgbd kitti

`fit` fits the logistic model of `crates/pipeline/src/calibration.rs` (success on the agreement,
the inlier ratio and the residual in grid cells), each named set weighted equally, prints its
weights, and the AUROC of each fitted set when it is left out of the fit.

DIR holds `pairs.json`: the list `eval --export-pairs` writes, or the `{"pairs": [...]}` of
`scripts/own_scans_data.py`. Success: RRE under --rre degrees and RTE under --rte (a fraction of
the target's bounding-box diagonal with --rte-relative). Needs numpy only.
"""

import argparse
import json
import math
import os
import shlex
import subprocess

import numpy as np

from scale_rules import errors, read_ply

FEATURES = [
    ("confidence", lambda r: r["confidence"]),
    ("agreement", lambda r: r["evidence"]["agreement"]),
    ("all_agreement", lambda r: r["evidence"]["all_agreement"]),
    ("agreeing", lambda r: r["evidence"]["agreeing"]),
    ("inlier_ratio", lambda r: r["evidence"]["inlier_ratio"]),
    ("-residual/cell", lambda r: -r["evidence"]["residual"] / r["evidence"]["cell"]),
    ("mean_weight", lambda r: r["mean_weight"]),
    ("icp_fitness", lambda r: r["icp_fitness"] if r.get("icp_fitness") is not None else float("nan")),
    ("overlap", lambda r: 0.5 * sum(r["predicted_overlap"])),
]


def diagonal(path):
    """The bounding-box diagonal of a binary little-endian float PLY or a KITTI .bin."""
    if path.endswith(".bin"):
        p = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    else:
        p = read_ply(path)
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def run(args):
    with open(os.path.join(args.dir, "pairs.json")) as f:
        listing = json.load(f)
    pairs = listing["pairs"] if isinstance(listing, dict) else listing
    with open(args.out, "w") as out:
        for p in pairs:
            src, tgt = os.path.join(args.dir, p["src"]), os.path.join(args.dir, p["tgt"])
            cmd = [args.register, src, tgt, "--checkpoint", args.checkpoint, "--json"] + shlex.split(args.args)
            r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            rre, rte = errors(r["transform"], p["gt"])
            limit = args.rte * diagonal(tgt) if args.rte_relative else args.rte
            row = {"set": args.name, "pair": p.get("name", p.get("index")), "rre": rre, "rte": rte,
                   "success": rre < args.rre and rte < limit}
            row.update({name: f(r) for name, f in FEATURES})
            out.write(json.dumps(row) + "\n")
            print(f"{row['pair']}: success {row['success']} confidence {row['confidence']:.3f}", flush=True)


def auroc(scores, labels):
    """P(score of a success > score of a failure), ties half."""
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    if not pos or not neg:
        return None
    wins = sum((a > b) + 0.5 * (a == b) for a in pos for b in neg)
    return wins / (len(pos) * len(neg))


def report(args):
    rows = [json.loads(l) for path in args.files for l in open(path)]
    sets = sorted({r["set"] for r in rows}) + ["all"]
    print("| figure | " + " | ".join(sets) + " |")
    print("|---|" + "---|" * len(sets))
    for name, _ in FEATURES:
        cells = []
        for s in sets:
            sub = [r for r in rows if (s == "all" or r["set"] == s) and not math.isnan(r[name])]
            a = auroc([r[name] for r in sub], [r["success"] for r in sub])
            cells.append("-" if a is None else f"{a:.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    print()
    for s in sets:
        sub = [r for r in rows if s == "all" or r["set"] == s]
        ok = [r for r in sub if r["success"]]
        bad = [r for r in sub if not r["success"]]
        below = lambda rs: sum(r["confidence"] < args.line for r in rs)
        print(f"{s}: {len(ok)} successes ({below(ok)} below {args.line}), "
              f"{len(bad)} failures ({below(bad)} below {args.line})")


SCALE_FREE = [
    lambda r: r["agreement"],
    lambda r: r["inlier_ratio"],
    lambda r: -r["-residual/cell"],
]


def logistic(rows, weight_sets, l2=1e-2):
    """Newton's method on the L2-regularised log-loss, each set's rows summing to one share."""
    rows = [r for r in rows if r["set"] in weight_sets]
    x = np.array([[f(r) for f in SCALE_FREE] + [1.0] for r in rows])
    y = np.array([r["success"] for r in rows], dtype=float)
    share = {s: sum(r["set"] == s for r in rows) for s in weight_sets}
    wt = np.array([len(rows) / (len(weight_sets) * share[r["set"]]) for r in rows])
    w = np.zeros(x.shape[1])
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-x @ w))
        g = x.T @ (wt * (p - y)) + l2 * w
        h = x.T @ (x * (wt * p * (1 - p))[:, None]) + l2 * np.eye(len(w))
        w -= np.linalg.solve(h, g)
    return w


def fit(args):
    rows = [json.loads(l) for path in args.files for l in open(path)]
    w = logistic(rows, args.sets)
    print("weights (agreement, inlier_ratio, residual/cell, bias):", ", ".join(f"{v:.2f}" for v in w))
    for out in args.sets:
        wo = logistic(rows, [s for s in args.sets if s != out])
        sub = [r for r in rows if r["set"] == out]
        p = [1.0 / (1.0 + math.exp(-(sum(wi * f(r) for wi, f in zip(wo, SCALE_FREE)) + wo[-1]))) for r in sub]
        a = auroc(p, [r["success"] for r in sub])
        print(f"{out} left out: AUROC {'-' if a is None else f'{a:.3f}'}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("run")
    r.add_argument("dir")
    r.add_argument("out")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--name", required=True)
    r.add_argument("--rre", type=float, required=True)
    r.add_argument("--rte", type=float, required=True)
    r.add_argument("--rte-relative", action="store_true")
    r.add_argument("--register", default="target/release/register")
    r.add_argument("--args", default="")
    p = sub.add_parser("report")
    p.add_argument("files", nargs="+")
    p.add_argument("--line", type=float, default=0.5)
    f = sub.add_parser("fit")
    f.add_argument("files", nargs="+")
    f.add_argument("--sets", nargs="+", required=True)
    args = ap.parse_args()
    {"run": run, "report": report, "fit": fit}[args.mode](args)


if __name__ == "__main__":
    main()
