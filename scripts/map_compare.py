#!/usr/bin/env python3
"""`map` against Open3D's multiway registration on real folders of scans with ground truth,
side by side in one run (BENCHMARKS.md, "Maps from a folder of scans").

  prepare OUT [--data ../shared/data] [--stanford DIR] [--seed S]
      Writes the folders with their truth (`truth.json`: each scan's pose into the world):
      OUT/rgbd/scans        the five depth frames of one room as 16-bit PNGs beside their
                            camera file, as the camera took them (a few centimetres apart);
      OUT/rgbd-moved/scans  the same frames back-projected, each moved by a random rigid
                            motion (any rotation, up to 1 m), so every pair needs a global
                            registration;
      OUT/stanford/scans    with --stanford: the bunny's range scans (PLY files of DIR) in
                            their scanners' frames, the truth from multi-start ICP between
                            every two scans, chained along the most certain pairs and checked
                            by the cycles they close.
  compare DIR --checkpoint CKPT [--voxel V] [--map BIN] [--rre DEG --rte DIST]
      Runs Open3D's multiway registration (FPFH + RANSAC + two-stage point-to-plane ICP for
      every pair, odometry edges between neighbours, loop closures between the others, the
      pose graph with the line process, the tutorial's parameters at voxel V; one run for each
      of --seeds, Open3D's RANSAC being random) and `map` on DIR/scans, each timed, and scores both against DIR/truth.json: the scan pairs whose
      relative pose is within the thresholds, the mean RRE and RTE over all pairs, the
      absolute trajectory error (RMS of the scan positions after the best rigid alignment).

    ~/.venv-o3d/bin/python scripts/map_compare.py prepare /tmp/maps
    ~/.venv-o3d/bin/python scripts/map_compare.py compare /tmp/maps/rgbd --checkpoint runs/X/best.ckpt

Needs Open3D and numpy: python3 -m venv ~/.venv-o3d && ~/.venv-o3d/bin/pip install open3d numpy
"""

import argparse
import glob
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time

import numpy as np
import open3d as o3d

from own_scans_data import icp_truth

FX = FY = 525.0
CX, CY = 319.5, 239.5
CAMERA = {"width": 640, "height": 480, "intrinsic_matrix": [FX, 0, 0, 0, FY, 0, CX, CY, 1], "depth_scale": 1000.0}
reg = o3d.pipelines.registration


def write_ply(path, points):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    o3d.io.write_point_cloud(path, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)), write_ascii=False)


def random_motion(rng, shift):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = rng.uniform(-shift, shift, 3)
    return m


def apply(m, p):
    return p @ m[:3, :3].T + m[:3, 3]


def save_truth(root, names, poses):
    with open(os.path.join(root, "truth.json"), "w") as f:
        json.dump({"scans": [{"file": n, "pose": p.tolist()} for n, p in zip(names, poses)]}, f, indent=1)


def back_project(path):
    d = np.asarray(o3d.io.read_image(path)).astype(np.float64)
    v, u = np.nonzero(d > 0)
    z = d[v, u] / 1000.0
    return np.stack([(u - CX) * z / FX, (v - CY) * z / FY, z], 1)


def prepare_rgbd(data, out, rng):
    lines = open(os.path.join(data, "rgbd", "trajectory.log")).read().split("\n")
    poses = [np.array([[float(v) for v in lines[5 * i + 1 + r].split()] for r in range(4)]) for i in range(5)]
    frames = sorted(glob.glob(os.path.join(data, "rgbd", "depth", "*.png")))
    root = os.path.join(out, "rgbd")
    os.makedirs(os.path.join(root, "scans", "depth"), exist_ok=True)
    for f in frames:
        shutil.copy(f, os.path.join(root, "scans", "depth", os.path.basename(f)))
    with open(os.path.join(root, "scans", "camera_intrinsic.json"), "w") as f:
        json.dump(CAMERA, f)
    names = [os.path.join("depth", os.path.basename(f)) for f in frames]
    save_truth(root, names, poses)
    # The same frames, each moved: its pose into the world becomes T_i M_i^-1.
    root = os.path.join(out, "rgbd-moved")
    names, moved = [], []
    for i, f in enumerate(frames):
        m = random_motion(rng, 1.0)
        name = f"frame_{i}.ply"
        write_ply(os.path.join(root, "scans", name), apply(m, back_project(f)))
        names.append(name)
        moved.append(poses[i] @ np.linalg.inv(m))
    save_truth(root, names, moved)


def prepare_stanford(folder, out):
    root = os.path.join(out, "stanford")
    names, clouds = [], []
    for f in sorted(glob.glob(os.path.join(folder, "*.ply"))):
        p = np.asarray(o3d.io.read_point_cloud(f).points, dtype=np.float64)
        if len(p) == 0:  # a PLY without its header: the vertex lines, then the range grid's
            rows = []
            for line in open(f):
                v = line.split()
                if len(v) < 3:
                    break
                rows.append([float(x) for x in v[:3]])
            p = np.array(rows)
        names.append(os.path.basename(f))
        clouds.append(p)
        write_ply(os.path.join(root, "scans", names[-1]), p)
    size = max(np.linalg.norm(c.max(0) - c.min(0)) for c in clouds)
    spacing = 0.004 * size
    edges = []
    for a in range(len(clouds)):
        for b in range(a + 1, len(clouds)):
            m, fit, second = icp_truth(clouds[a], clouds[b], spacing, range(0, 360, 30), (-60, 0, 60))
            unique = fit >= 2 * second
            print(f"{names[a]}-{names[b]}: surface share {fit:.3f}, next best {second:.3f}: {'unique' if unique else 'ambiguous'}")
            if unique:
                edges.append((fit, a, b, m))
    # Chain the most certain unique pairs from the first scan (Prim), check the others.
    poses = {0: np.eye(4)}
    while True:
        nxt = [e for e in sorted(edges, key=lambda e: -e[0]) if (e[1] in poses) != (e[2] in poses)]
        if not nxt:
            break
        _, a, b, m = nxt[0]  # m: a into b; pose_b^-1 pose_a = m
        if a in poses:
            poses[b] = poses[a] @ np.linalg.inv(m)
        else:
            poses[a] = poses[b] @ m
    for _, a, b, m in edges:
        if a in poses and b in poses:
            err = np.linalg.inv(m) @ np.linalg.inv(poses[b]) @ poses[a]
            print(f"  cycle check {names[a]}-{names[b]}: {angle(err[:3, :3]):.3f} deg, {np.linalg.norm(err[:3, 3]) * 1000:.2f} mm")
    kept = sorted(poses)
    if len(kept) < len(names):
        print("left out (no unique pair joins them):", [names[i] for i in range(len(names)) if i not in poses])
        for i in range(len(names)):
            if i not in poses:
                os.remove(os.path.join(root, "scans", names[i]))
    save_truth(root, [names[i] for i in kept], [poses[i] for i in kept])


def angle(r):
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2))))


def read_scan(dir_, name):
    path = os.path.join(dir_, name)
    if path.endswith(".png"):
        return back_project(path)
    return np.asarray(o3d.io.read_point_cloud(path).points)


def open3d_multiway(dir_, names, voxel):
    """Open3D's multiway registration tutorial, with FPFH + RANSAC before the pairwise ICP."""
    pcds, feats = [], []
    for n in names:
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(read_scan(dir_, n))).voxel_down_sample(voxel)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        feats.append(reg.compute_fpfh_feature(c, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)))
        pcds.append(c)
    coarse, fine = 15 * voxel, 1.5 * voxel
    graph = reg.PoseGraph()
    odometry = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odometry))
    for s in range(len(pcds)):
        for t in range(s + 1, len(pcds)):
            ransac = reg.registration_ransac_based_on_feature_matching(
                pcds[s], pcds[t], feats[s], feats[t], True, 1.5 * voxel,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
                reg.RANSACConvergenceCriteria(100000, 0.999))
            icp = reg.registration_icp(pcds[s], pcds[t], coarse, ransac.transformation, reg.TransformationEstimationPointToPlane())
            icp = reg.registration_icp(pcds[s], pcds[t], fine, icp.transformation, reg.TransformationEstimationPointToPlane())
            info = reg.get_information_matrix_from_point_clouds(pcds[s], pcds[t], fine, icp.transformation)
            if t == s + 1:
                odometry = icp.transformation @ odometry
                graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odometry)))
                graph.edges.append(reg.PoseGraphEdge(s, t, icp.transformation, info, uncertain=False))
            else:
                graph.edges.append(reg.PoseGraphEdge(s, t, icp.transformation, info, uncertain=True))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=fine, edge_prune_threshold=0.25, reference_node=0)
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(), option)
    return [np.asarray(n.pose) for n in graph.nodes]


def horn(a, b):
    """The rigid motion taking points a onto b (least squares)."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return r, cb - r @ ca


def score(truth, poses, groups, rre, rte):
    n = len(truth)
    rows = []
    for i in range(n):
        for j in range(i + 1, n):
            gt = np.linalg.inv(truth[j]) @ truth[i]
            if groups[i] != groups[j]:
                rows.append((180.0, float("inf"), False))
                continue
            est = np.linalg.inv(poses[j]) @ poses[i]
            err = np.linalg.inv(gt) @ est
            e_r, e_t = angle(err[:3, :3]), np.linalg.norm(est[:3, 3] - gt[:3, 3])
            rows.append((e_r, e_t, e_r < rre and e_t < rte))
    main = [k for k in range(n) if groups[k] == groups[0]]
    a = np.array([poses[k][:3, 3] for k in main])
    b = np.array([truth[k][:3, 3] for k in main])
    r, t = horn(a, b) if len(main) >= 3 else (np.eye(3), b.mean(0) - a.mean(0))
    ate = math.sqrt(np.mean(np.sum((a @ r.T + t - b) ** 2, 1)))
    return {
        "registered": sum(ok for _, _, ok in rows),
        "pairs": len(rows),
        "rre_mean": float(np.mean([e for e, _, _ in rows])),
        "rte_mean": float(np.mean([e for _, e, _ in rows])),
        "ate": ate,
    }


def compare(args):
    truth_doc = json.load(open(os.path.join(args.dir, "truth.json")))
    names = [s["file"] for s in truth_doc["scans"]]
    truth = [np.array(s["pose"]) for s in truth_doc["scans"]]
    scans = os.path.join(args.dir, "scans")
    o3d_runs = []
    for seed in args.seeds:
        # Open3D's RANSAC draws from its own generator: seeded, a run repeats itself.
        o3d.utility.random.seed(seed)
        clock = time.time()
        o3d_runs.append((seed, open3d_multiway(scans, names, args.voxel), time.time() - clock))
    out = os.path.join(args.dir, "map-out")
    clock = time.time()
    subprocess.run([args.map, scans, "--checkpoint", args.checkpoint, "--out", out, "--json"] + shlex.split(args.map_args),
                   check=True, stdout=subprocess.DEVNULL)
    ours_seconds = time.time() - clock
    ours = json.load(open(os.path.join(out, "poses.json")))
    by_name = {s["file"]: s for s in ours["scans"]}
    our_poses = [np.array(by_name[n]["pose"]) for n in names]
    our_groups = [by_name[n]["group"] for n in names]
    kept = sum(e["status"] == "kept" for e in ours["edges"])
    print(f"{args.dir}: {len(names)} scans, thresholds RRE < {args.rre} deg, RTE < {args.rte}")
    print("| method | pairs registered | mean RRE (deg) | mean RTE | ATE | time (s) |")
    print("|---|---|---|---|---|---|")
    rows = [(f"Open3D multiway (FPFH + RANSAC + ICP, voxel {args.voxel}, seed {seed})", poses, [0] * len(names), seconds)
            for seed, poses, seconds in o3d_runs]
    rows.append((f"superreg `map` ({kept} of {len(ours['edges'])} edges kept, {ours['groups']} group(s))", our_poses, our_groups, ours_seconds))
    for label, poses, groups, seconds in rows:
        s = score(truth, poses, groups, args.rre, args.rte)
        print(f"| {label} | {s['registered']} / {s['pairs']} | {s['rre_mean']:.3f} | {s['rte_mean']:.4f} | {s['ate']:.4f} | {seconds:.1f} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prepare")
    p.add_argument("out")
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--stanford")
    p.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("compare")
    c.add_argument("dir")
    c.add_argument("--checkpoint", required=True)
    c.add_argument("--voxel", type=float, default=0.02)
    c.add_argument("--map", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", "target"), "release", "map"))
    c.add_argument("--rre", type=float, default=10.0)
    c.add_argument("--rte", type=float, default=0.1)
    c.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2],
                   help="Open3D's RANSAC seeds, a row each (none: map alone)")
    c.add_argument("--map-args", default="", help="further arguments for map, one string")
    args = ap.parse_args()
    if args.cmd == "prepare":
        rng = np.random.default_rng(args.seed)
        prepare_rgbd(args.data, args.out, rng)
        if args.stanford:
            prepare_stanford(args.stanford, args.out)
    else:
        compare(args)


if __name__ == "__main__":
    sys.exit(main())
