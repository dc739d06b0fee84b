#!/usr/bin/env python3
"""A geometric reference for the orientation search on the pairs of
`scripts/own_scans_data.py` (BENCHMARKS.md, "The orientation search"): Open3D point-to-plane ICP
started from each of the cube's 24 rotations of the source (about the clouds' centroids), two
stages (4 then 1.5 voxels, voxel 2 % of the target's diagonal), the result with the best Open3D
fitness kept. No features and no learning: what the 24 orientations and ICP give alone.
Success as in `scripts/own_scans_eval.py`.

    ~/.venv-o3d/bin/python scripts/own_scans_multistart.py DIR
"""

import itertools
import json
import os
import sys

import numpy as np
import open3d as o3d

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from own_scans_eval import THRESHOLDS, errors, read  # noqa: E402


def cube():
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product([1, -1], repeat=3):
            m = np.zeros((3, 3))
            for i, (p, s) in enumerate(zip(perm, signs)):
                m[i, p] = s
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


def main():
    d = sys.argv[1]
    spec = json.load(open(os.path.join(d, "pairs.json")))
    rre_max, rte_of = THRESHOLDS[spec["kind"]]
    reg = o3d.pipelines.registration
    picked = ceiling = 0
    for p in spec["pairs"]:
        src, tgt = read(os.path.join(d, p["src"])), read(os.path.join(d, p["tgt"]))
        diag = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        vox = 0.02 * diag
        s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)).voxel_down_sample(vox)
        t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt)).voxel_down_sample(vox)
        for c in (s, t):
            c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * vox, max_nn=30))
        cs, ct = np.asarray(s.points).mean(0), np.asarray(t.points).mean(0)
        best, any_ok = None, False
        for r in cube():
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = r, ct - r @ cs
            for dist in [4 * vox, 1.5 * vox]:
                pose = reg.registration_icp(s, t, dist, pose, reg.TransformationEstimationPointToPlane(),
                                            reg.ICPConvergenceCriteria(max_iteration=60)).transformation
            fitness = reg.evaluate_registration(s, t, 1.5 * vox, pose).fitness
            rre, rte = errors(pose, p["gt"])
            ok = rre < rre_max and rte < rte_of(diag)
            any_ok |= ok
            if best is None or fitness > best[0]:
                best = (fitness, ok)
        picked += best[1]
        ceiling += any_ok
        print(f"{p['name']:>20} overlap {p['overlap']:.2f}  picked {int(best[1])}  some start right {int(any_ok)}")
    n = len(spec["pairs"])
    print(f"\n{spec['kind']}: multi-start ICP picked by fitness {picked}/{n}; some start right {ceiling}/{n}")


if __name__ == "__main__":
    main()
