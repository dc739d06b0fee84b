#!/usr/bin/env python3
"""The classical baseline on the pairs `eval --export-pairs DIR` wrote: Open3D's FPFH features
and feature-matching RANSAC, scored with superreg's success rule (RRE < 10 deg and RTE < 0.1
by default, the ModelNet and demo criterion) and, given `--ours PAIRS_JSON` (the `pairs.json`
that `eval` writes beside its report), side by side with the model on the same pairs.

Set-up (not needed by the build or the tests):
    python3 -m venv ~/.venv-o3d && ~/.venv-o3d/bin/pip install open3d numpy
    (Debian also needs `apt-get install libusb-1.0-0 libgomp1` for Open3D's wheel)

    ~/.venv-o3d/bin/python scripts/fpfh_ransac.py DIR --voxel 0.05 --ours REPORT_DIR/pairs.json
    ~/.venv-o3d/bin/python scripts/fpfh_ransac.py DIR --voxel 0.08 --icp 0.16 --ours ...

The parameters follow Open3D's global-registration tutorial, in multiples of `--voxel`: normals
from 2 voxels (30 neighbours at most), FPFH from 5 (100 at most), a RANSAC inlier distance of
1.5 voxels, 4-point hypotheses, edge-length and distance checkers, 100,000 iterations at
confidence 0.999, mutual filter off. `--voxel` accepts several sizes; each is reported.
Open3D runs RANSAC on several threads, so its figures move by a few points from run to run
even with the seed set.
"""

import argparse
import json
import math
import os
import time

import numpy as np
import open3d as o3d


def rre_deg(r_est, r_gt):
    c = (np.trace(r_gt.T @ r_est) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def features(points, voxel):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    down = cloud.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return down, fpfh


def register(src, tgt, voxel):
    reg = o3d.pipelines.registration
    s, fs = features(src, voxel)
    t, ft = features(tgt, voxel)
    d = 1.5 * voxel
    result = reg.registration_ransac_based_on_feature_matching(
        s,
        t,
        fs,
        ft,
        False,
        d,
        reg.TransformationEstimationPointToPoint(False),
        4,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    return np.asarray(result.transformation)


def icp(src, tgt, init, reach):
    """Point-to-plane ICP from `init` on the clouds as exported, in two stages like superreg's
    `[register] refine = "icp"`: within `reach`, then within a quarter of it (normals from the
    target's 16 nearest neighbours, 60 iterations a stage)."""
    reg = o3d.pipelines.registration
    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    t.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    pose = init
    for d in (reach, 0.25 * reach):
        pose = reg.registration_icp(
            s, t, d, pose, reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=60)
        ).transformation
    return np.asarray(pose)


def read_points(path):
    return np.asarray(o3d.io.read_point_cloud(path).points, dtype=np.float64)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="folder written by `eval --export-pairs`")
    ap.add_argument("--voxel", type=float, nargs="+", default=[0.05])
    ap.add_argument("--rre", type=float, default=10.0, help="success: RRE below this (deg)")
    ap.add_argument("--rte", type=float, default=0.1, help="success: RTE below this")
    ap.add_argument("--ours", help="eval's pairs.json on the same split, for a side-by-side line")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the per-pair results here")
    ap.add_argument(
        "--icp",
        type=float,
        metavar="REACH",
        help="refine every estimate by point-to-plane ICP within REACH, then REACH / 4 (superreg's "
        "refinement: 2 grid cells, 0.16 on the demo); also scores ICP alone from the identity",
    )
    args = ap.parse_args()
    o3d.utility.random.seed(args.seed)
    pairs = json.load(open(os.path.join(args.dir, "pairs.json")))
    clouds = [
        (read_points(os.path.join(args.dir, p["src"])), read_points(os.path.join(args.dir, p["tgt"])))
        for p in pairs
    ]
    def row(p, est):
        gt = np.asarray(p["gt"])
        rre = rre_deg(est[:3, :3], gt[:3, :3])
        rte = float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))
        return {"index": p["index"], "rre_deg": rre, "rte": rte, "success": rre < args.rre and rte < args.rte}

    out = {}
    if args.icp:
        rows = [row(p, icp(src, tgt, np.eye(4), args.icp)) for p, (src, tgt) in zip(pairs, clouds)]
        out["icp"] = rows
        print(line(f"ICP alone from the identity (reach {args.icp})", rows))
    for voxel in args.voxel:
        rows, refined, clock = [], [], time.perf_counter()
        for p, (src, tgt) in zip(pairs, clouds):
            est = register(src, tgt, voxel)
            rows.append(row(p, est))
            if args.icp:
                refined.append(row(p, icp(src, tgt, est, args.icp)))
        seconds = (time.perf_counter() - clock) / max(1, len(rows))
        out[str(voxel)] = rows
        print(line(f"FPFH + RANSAC (voxel {voxel})", rows) + f", {seconds:.3f} s a pair")
        if args.icp:
            out[f"{voxel}+icp"] = refined
            print(line(f"FPFH + RANSAC (voxel {voxel}) + ICP", refined))
    if args.ours:
        ours = json.load(open(args.ours))
        print(line("superreg (eval's pairs.json)", ours))
    if args.json:
        json.dump(out, open(args.json, "w"), indent=1)


def line(name, rows):
    n = len(rows)
    rre = sorted(r["rre_deg"] for r in rows)
    return (
        f"{name}: {n} pairs, success {100.0 * sum(r['success'] for r in rows) / n:.1f} %, "
        f"mean RRE {sum(rre) / n:.3f} deg, median RRE {rre[n // 2]:.3f} deg, "
        f"mean RTE {sum(r['rte'] for r in rows) / n:.4f}"
    )


if __name__ == "__main__":
    main()
