#!/usr/bin/env python3
"""Scores superreg's `register` and Open3D's FPFH + RANSAC + ICP on the pairs of
`scripts/own_scans_data.py` (the "your own scans" benchmark of BENCHMARKS.md), side by side.

For each pair of DIR/pairs.json: superreg (`register SRC TGT --checkpoint CKPT --json`, with
`--refine icp`, or `--refine none` with --no-icp) and FPFH + RANSAC (Open3D's global-registration tutorial: normals
from 2 voxels, FPFH from 5, RANSAC at 1.5 voxels with the edge-length and distance checkers,
100,000 iterations) refined by the same two ICP stages `register` ends with (point-to-plane, 60
iterations each: at the voxel within 1.5 voxels, then at a third of it within a quarter of
that), at every voxel size of --voxel (a fraction of the target's bounding-box diagonal with
--relative). Success: RRE and RTE under the kind's thresholds (rgbd: 10 deg, 0.1 m; kitti: 5
deg, 2 m; objects: 10 deg, 5 % of the target's diagonal). Prints the success counts by pair
family and by overlap (below 0.3, 0.3-0.6, above), for each split of the pairs ("held-out":
between scans training never saw; "dev": between training scans), and writes every pair's
errors with --json. --split scores one split only.

    ~/.venv-o3d/bin/python scripts/own_scans_eval.py DIR --checkpoint runs/scans/best.ckpt \\
        --register target/release/register --voxel 0.05 [--relative] [--split held-out] [--json OUT.json]
"""

import argparse
import json
import math
import os
import subprocess
import time

import numpy as np
import open3d as o3d

THRESHOLDS = {"rgbd": (10.0, lambda d: 0.1), "kitti": (5.0, lambda d: 2.0), "objects": (10.0, lambda d: 0.05 * d)}


def errors(est, gt):
    est, gt = np.asarray(est), np.asarray(gt)
    c = (np.trace(gt[:3, :3].T @ est[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c)))), float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))


def read(path):
    if path.endswith(".bin"):
        p = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    else:
        p = np.asarray(o3d.io.read_point_cloud(path).points, dtype=np.float64)
    return p


def fpfh_icp(src, tgt, voxel):
    reg = o3d.pipelines.registration

    def prep(p):
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(c, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return c, f

    (s, fs), (t, ft) = prep(src), prep(tgt)
    d = 1.5 * voxel
    r = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, False, d, reg.TransformationEstimationPointToPoint(False), 4,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    return two_stage_icp(src, s, t, tgt, voxel, r.transformation)


def two_stage_icp(src, s, t, tgt, voxel, init):
    """`register`'s refinement in Open3D: point-to-plane on the clouds at `voxel` within 1.5
    voxels, then on them at a third of it within a quarter of that, 60 iterations a stage."""
    reg = o3d.pipelines.registration
    stop = reg.ICPConvergenceCriteria(max_iteration=60)
    d = 1.5 * voxel
    m = reg.registration_icp(s, t, d, init, reg.TransformationEstimationPointToPlane(), stop).transformation
    fine = voxel / 3

    def at(p):
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(fine)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        return c

    m = reg.registration_icp(at(src), at(tgt), d / 4, m, reg.TransformationEstimationPointToPlane(), stop)
    return np.asarray(m.transformation)


def scan_pair(p):
    """The two scans a pair is made of: its name up to the variant ("0-4", "bun045-top3")."""
    return p["name"].split("_")[0]


def bins(rows, key):
    out = {}
    for lo, hi, name in [(0, 0.3, "<0.3"), (0.3, 0.6, "0.3-0.6"), (0.6, 1.01, ">=0.6")]:
        inside = [r for r in rows if lo <= r["overlap"] < hi]
        out[name] = (sum(r[key] for r in inside), len(inside))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--register", default="target/release/register")
    ap.add_argument("--voxel", type=float, nargs="+", required=True)
    ap.add_argument("--relative", action="store_true", help="--voxel as fractions of the target's diagonal")
    ap.add_argument("--no-icp", action="store_true", help="superreg without --refine icp")
    ap.add_argument("--extra", nargs="*", default=[], help="more arguments for register")
    ap.add_argument("--json")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", help="score only the pairs of this split (held-out, dev)")
    args = ap.parse_args()
    o3d.utility.random.seed(args.seed)
    spec = json.load(open(os.path.join(args.dir, "pairs.json")))
    rre_max, rte_of = THRESHOLDS[spec["kind"]]
    rows = []
    for p in spec["pairs"]:
        if args.split and p.get("split", "all") != args.split:
            continue
        sp, tp = os.path.join(args.dir, p["src"]), os.path.join(args.dir, p["tgt"])
        src, tgt = read(sp), read(tp)
        diag = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        rte_max = rte_of(diag)
        cmd = [args.register, sp, tp, "--checkpoint", args.checkpoint, "--json"] + args.extra
        cmd += ["--refine", "none" if args.no_icp else "icp"]
        clock = time.time()
        out = subprocess.run(cmd, capture_output=True, text=True)
        ours_s = time.time() - clock
        if out.returncode != 0:
            print(f"{p['name']}: register failed: {out.stderr.strip()}")
            ours = {"transform": np.eye(4).tolist()}
        else:
            ours = json.loads(out.stdout)
        r_o, t_o = errors(ours["transform"], p["gt"])
        row = {"name": p["name"], "family": p["family"], "split": p.get("split", "all"), "scans": scan_pair(p),
               "overlap": p["overlap"], "ours_rre": r_o, "ours_rte": t_o,
               "ours": r_o < rre_max and t_o < rte_max, "ours_s": ours_s}
        for v in args.voxel:
            voxel = v * diag if args.relative else v
            clock = time.time()
            est = fpfh_icp(src, tgt, voxel)
            r_f, t_f = errors(est, p["gt"])
            row[f"fpfh_{v}"] = r_f < rre_max and t_f < rte_max
            row[f"fpfh_{v}_rre"], row[f"fpfh_{v}_rte"] = r_f, t_f
            row[f"fpfh_{v}_s"] = time.time() - clock
        rows.append(row)
        fp = " ".join(f"{int(row[f'fpfh_{v}'])}({row[f'fpfh_{v}_rre']:.1f})" for v in args.voxel)
        print(f"{p['name']:>20} overlap {p['overlap']:.2f}  ours {int(row['ours'])} (RRE {r_o:6.2f} RTE {t_o:.3f})  fpfh {fp}")
    keys = ["ours"] + [f"fpfh_{v}" for v in args.voxel]
    for split in sorted({r["split"] for r in rows}):
        part = [r for r in rows if r["split"] == split]
        m = len({r["scans"] for r in part})
        print(f"\n{spec['kind']}, {split}: {len(part)} pairs from {m} scan pairs")
        for k in keys:
            fam = {}
            for r in part:
                a, n = fam.get(r["family"], (0, 0))
                fam[r["family"]] = (a + r[k], n + 1)
            b = bins(part, k)
            ok = [r for r in part if r[k]]
            rre = sum(r[f"{k}_rre"] for r in part) / len(part)
            print(f"  {k:>12}: {len(ok)}/{len(part)} (mean RRE {rre:.2f} deg)  by family "
                  + ", ".join(f"{f} {a}/{n}" for f, (a, n) in fam.items())
                  + "  by overlap " + ", ".join(f"{o} {a}/{n}" for o, (a, n) in b.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
