#!/usr/bin/env python3
"""Pseudo-labels for the "your own scans" benchmark (BENCHMARKS.md): the model's own confident
estimates between distinct scans of a folder, checked by cycle consistency, scored against the
ground truth the model never sees.

Every scan of DIR/scans is first moved by a random rigid motion (a user's scans come each in
its sensor's frame; the views that `scripts/own_scans_data.py` writes for one mesh share the
mesh's frame, which would make every estimate a trivial identity). Then `register --json` runs
on every two scans, the estimate is mapped back into the folder's frames, and a pair is kept
when some third scan closes a cycle with it: T_jk T_ij = T_ik within --cycle-deg and
--cycle-frac of the scans' diagonal. Scoring (objects folders): two views of one mesh (names
`MESH_viewK`) overlap and their true pose is the identity in the folder's frames; views of
different meshes do not overlap, so any estimate between them is a wrong label.

    ~/.venv-o3d/bin/python scripts/own_scans_pseudo.py /tmp/own/objects \\
        --checkpoint runs/objects_local/best.ckpt --register target/release/register \\
        --out /tmp/pseudo.json

Writes OUT (the kept pairs: the scans' paths and the 4x4 pose mapping src into tgt, with
their scores) and prints how many of the kept labels are right.
"""

import argparse
import glob
import itertools
import json
import os
import subprocess

import numpy as np
import open3d as o3d

from own_scans_data import random_rotation
from own_scans_eval import errors


def mesh(path):
    return os.path.basename(path).rsplit("_view", 1)[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--register", default="target/release/register")
    ap.add_argument("--out", required=True)
    ap.add_argument("--work", default=None, help="where the moved scans go (default OUT's folder)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cycle-deg", type=float, default=5.0)
    ap.add_argument("--cycle-frac", type=float, default=0.02)
    ap.add_argument("--success-deg", type=float, default=10.0)
    ap.add_argument("--success-frac", type=float, default=0.05)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    scans = sorted(glob.glob(os.path.join(args.dir, "scans", "*.ply")))
    work = args.work or os.path.join(os.path.dirname(os.path.abspath(args.out)), "pseudo_moved")
    os.makedirs(work, exist_ok=True)
    clouds = [np.asarray(o3d.io.read_point_cloud(p).points) for p in scans]
    diag = [float(np.linalg.norm(c.max(0) - c.min(0))) for c in clouds]
    motions, moved = [], []
    for path, c, d in zip(scans, clouds, diag):
        m = np.eye(4)
        m[:3, :3] = random_rotation(rng, "any")
        m[:3, 3] = rng.normal(size=3) * d
        out = os.path.join(work, os.path.basename(path))
        o3d.io.write_point_cloud(out, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c @ m[:3, :3].T + m[:3, 3])))
        motions.append(m)
        moved.append(out)

    est = {}
    for i, j in itertools.combinations(range(len(scans)), 2):
        r = subprocess.run(
            [args.register, moved[i], moved[j], "--checkpoint", args.checkpoint, "--json"],
            capture_output=True, text=True,
        )
        if r.returncode != 0:  # e.g. two scans at scales too far apart: no estimate, no label
            print(f"{os.path.basename(scans[i])} -> {os.path.basename(scans[j])}: {r.stderr.strip().splitlines()[-1]}")
            continue
        out = json.loads(r.stdout)
        t = np.linalg.inv(motions[j]) @ np.asarray(out["transform"]) @ motions[i]
        est[(i, j)] = (t, out)
        est[(j, i)] = (np.linalg.inv(t), out)
        print(f"{os.path.basename(scans[i])} -> {os.path.basename(scans[j])}: confidence {out['confidence']:.2f}", flush=True)

    def consistent(i, j, k):
        if not all(p in est for p in [(i, j), (j, k), (i, k)]):
            return False
        d = max(diag[i], diag[j], diag[k])
        rre, rte = errors(est[(j, k)][0] @ est[(i, j)][0], est[(i, k)][0])
        return rre < args.cycle_deg and rte < args.cycle_frac * d

    kept = []
    n = len(scans)
    for i, j in itertools.combinations(range(n), 2):
        if (i, j) not in est:
            continue
        closing = [k for k in range(n) if k not in (i, j) and consistent(i, j, k)]
        t, out = est[(i, j)]
        same = mesh(scans[i]) == mesh(scans[j])
        rre, rte = errors(t, np.eye(4))
        right = same and rre < args.success_deg and rte < args.success_frac * diag[j]
        row = {
            "src": os.path.abspath(scans[i]), "tgt": os.path.abspath(scans[j]),
            "transform": t.tolist(), "confidence": out["confidence"],
            "likely_wrong": out["likely_wrong"], "cycles": len(closing),
            "same_mesh": same, "right": bool(right), "rre": rre,
        }
        if closing:
            kept.append(row)
        est[(i, j)] = (t, out, row)

    rows = [v[2] for k, v in est.items() if len(v) == 3]
    same = [r for r in rows if r["same_mesh"]]
    print(f"pairs: {len(rows)}; of one mesh: {len(same)}, registered right: {sum(r['right'] for r in same)}")
    for name, sel in [
        ("cycle-consistent", [r for r in rows if r["cycles"] > 0]),
        ("not likely_wrong", [r for r in rows if not r["likely_wrong"]]),
        ("both", [r for r in rows if r["cycles"] > 0 and not r["likely_wrong"]]),
    ]:
        print(f"{name}: kept {len(sel)}, right {sum(r['right'] for r in sel)}, of one mesh {sum(r['same_mesh'] for r in sel)}")
    with open(args.out, "w") as f:
        json.dump({"pairs": kept, "all": rows}, f, indent=1)


if __name__ == "__main__":
    main()
