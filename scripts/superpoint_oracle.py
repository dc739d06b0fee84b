#!/usr/bin/env python3
"""How precise superpoint matching can be on a grid, with perfect matches: on the pairs that
`eval --export-pairs DIR` wrote, pool each cloud on a grid of `--cell` (barycentres of the
points in each cell, as the last pyramid level does with voxelize_input = false), match every
source superpoint to its nearest target superpoint under the ground truth, and solve Kabsch on
(a) the matches closer than `--inlier` and (b) the closest 15 % (the top-k filter's count).
The RRE left is the floor the grid puts under the model's matches; a model above it is
limited by its matching, not by its superpoints.

    ~/.venv-o3d/bin/python scripts/superpoint_oracle.py DIR --cell 0.16
(the same venv as scripts/fpfh_ransac.py; Open3D reads the PLY files.)
"""

import argparse
import json
import math
import os

import numpy as np
import open3d as o3d


def pool(points, cell):
    keys = np.floor(points / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = inverse.max() + 1
    sums = np.zeros((n, 3))
    np.add.at(sums, inverse, points)
    return sums / np.bincount(inverse, minlength=n)[:, None]


def kabsch(a, b):
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    return vt.T @ d @ u.T


def rre_deg(r, r_gt):
    c = (np.trace(r_gt.T @ r) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir")
    ap.add_argument("--cell", type=float, default=0.16)
    ap.add_argument("--inlier", type=float, default=0.1)
    args = ap.parse_args()
    pairs = json.load(open(os.path.join(args.dir, "pairs.json")))
    read = lambda name: np.asarray(o3d.io.read_point_cloud(os.path.join(args.dir, name)).points)
    errors = {"matches closer than --inlier": [], "closest 15 %": []}
    counts = []
    for p in pairs:
        gt = np.asarray(p["gt"])
        s, t = pool(read(p["src"]), args.cell), pool(read(p["tgt"]), args.cell)
        counts.append(len(s))
        moved = s @ gt[:3, :3].T + gt[:3, 3]
        dist = np.linalg.norm(moved[:, None] - t[None], axis=2)
        j = dist.argmin(1)
        d = dist[np.arange(len(s)), j]
        k = max(3, int(0.15 * len(s)))
        for name, mask in [
            ("matches closer than --inlier", d < args.inlier),
            ("closest 15 %", d <= np.sort(d)[k - 1]),
        ]:
            errors[name].append(rre_deg(kabsch(s[mask], t[j[mask]]), gt[:3, :3]))
    print(f"{len(pairs)} pairs, grid {args.cell}: median {int(np.median(counts))} source superpoints")
    for name, v in errors.items():
        v = np.asarray(v)
        print(
            f"  {name}: RRE median {np.median(v):.2f} deg, 90th percentile {np.percentile(v, 90):.2f} deg, "
            f"below 10 deg {100 * (v < 10).mean():.1f} %"
        )


if __name__ == "__main__":
    main()
