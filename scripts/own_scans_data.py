#!/usr/bin/env python3
"""Real multi-view test data with ground truth for the "your own scans" benchmark
(BENCHMARKS.md), made from the samples in ../shared/data. For each kind it writes a folder of
scans with no poses (what `train configs/scans.toml --set dataset.root=...` trains on) and a
`pairs.json` of real pairs between distinct scans with their ground truth, which the model never
sees:

  rgbd/scans      the five depth frames of one room, back-projected (PrimeSense intrinsics),
                  in their own camera frames. Pairs: every two frames (ground truth from the
                  camera poses, inv(T_j) T_i), the same with the source moved by a random
                  rigid motion, and low-overlap crops of them (the source keeps the left
                  columns of its frame, the target the right ones, as two narrower cameras
                  turned apart would), moved too.
  kitti/scans     the two KITTI sweeps. Pairs: the sweeps (ground truth: point-to-plane ICP
                  from the identity, the usual KITTI refinement) with random yaw motions, and
                  low-overlap sector crops (each sweep keeps an azimuth range, the ranges
                  sharing 15-40 %), moved.
  objects/scans   views of the eight ModelNet meshes, in each mesh's own units: points sampled
                  on the surface, the part visible from a virtual camera kept (Open3D's hidden
                  point removal), three cameras a mesh. Pairs: every two views of a mesh, the
                  source moved by a random rotation and translation, and low-overlap crops of
                  them (the two sides of a random slab, sharing 15-40 %), moved.

  stanford/scans  with --stanford DIR: real range scans of one object (the PLY files of DIR,
                  e.g. the Stanford bunny's), in their scanners' frames. Pairs: every two scans
                  whose ground truth multi-start ICP finds unambiguously, the source moved by a
                  random rotation, and low-overlap crops of them, moved.

Moved or cropped sources are written under <kind>/pairs/, never into the scans folder.

With --held-out NAME..., the scans of those names (file stems: frame_0, bun045, ...) are written
to <kind>/held-out/ instead of <kind>/scans/, so a model trained on scans/ has never seen them.
Each pair then has a "split": "held-out" (both scans held out: the scored set, each scan pair
with --variants moved and --variants low-overlap pairs), or "dev" (both training scans: the
development set, transductive); pairs joining the two are not written.

    ~/.venv-o3d/bin/python scripts/own_scans_data.py OUT_DIR [--data ../shared/data] [--stanford DIR]
        [--kinds rgbd stanford] [--held-out frame_0 frame_4 bun045 bun315 top3] [--variants 6]

Needs Open3D and numpy (set-up in scripts/fpfh_ransac.py).
"""

import argparse
import glob
import json
import math
import os

import numpy as np
import open3d as o3d

FX = FY = 525.0
CX, CY = 319.5, 239.5


def random_rotation(rng, mode):
    if mode == "any":
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    axis = np.array(mode, dtype=float)  # an up axis: a yaw, plus a small tilt
    yaw = rotation_about(axis, rng.uniform(0, 2 * math.pi))
    side = np.cross(axis, rng.normal(size=3))
    return rotation_about(side, math.radians(rng.normal(0, 5))) @ yaw


def rotation_about(axis, angle):
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def rigid(r, t):
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


def apply(m, p):
    return p @ m[:3, :3].T + m[:3, 3]


def write_ply(path, points):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pts = np.ascontiguousarray(points, dtype=np.float32)
    with open(path, "wb") as f:
        f.write(
            b"ply\nformat binary_little_endian 1.0\nelement vertex %d\n"
            b"property float x\nproperty float y\nproperty float z\nend_header\n" % len(pts)
        )
        f.write(pts.tobytes())


def overlap_ratio(src, tgt, gt, radius):
    """Shared points over the smaller cloud, on grids of `radius`, under the ground truth."""
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(apply(gt, src))).voxel_down_sample(radius)
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt)).voxel_down_sample(radius)
    ta, tb = o3d.geometry.KDTreeFlann(b), o3d.geometry.KDTreeFlann(a)
    na = sum(ta.search_radius_vector_3d(p, radius * 1.5)[0] > 0 for p in np.asarray(a.points))
    nb = sum(tb.search_radius_vector_3d(p, radius * 1.5)[0] > 0 for p in np.asarray(b.points))
    return float(max(na / len(a.points), nb / len(b.points)))


HELD_OUT = set()  # scan names written to held-out/ (--held-out)
VARIANTS = 1  # moved and low-overlap pairs of each held-out scan pair (--variants)


def scan_path(root, name, ext=".ply"):
    """Where scan `name` goes: held-out/ when it is held out, else scans/."""
    return os.path.join(root, "held-out" if name in HELD_OUT else "scans", name + ext)


def split_of(a, b):
    """The split of a pair of scans `a`, `b`: "held-out", "dev", or None (one of each)."""
    held = (a in HELD_OUT) + (b in HELD_OUT)
    return "held-out" if held == 2 else "dev" if held == 0 else None


def variants(a, b):
    """Moved and low-overlap pairs to write for scans `a`, `b` (0: the pair is not written)."""
    split = split_of(a, b)
    return 0 if split is None else VARIANTS if split == "held-out" else 1


class Pairs:
    def __init__(self, root, kind, radius):
        self.root, self.kind, self.radius, self.list = root, kind, radius, []
        self.split = "all"

    def add(self, name, src_path, src, tgt_path, tgt, gt, family):
        self.list.append(
            {
                "name": name,
                "src": os.path.relpath(src_path, self.root),
                "tgt": os.path.relpath(tgt_path, self.root),
                "gt": gt.tolist(),
                "overlap": overlap_ratio(src, tgt, gt, self.radius),
                "family": family,
                "split": self.split,
            }
        )

    def moved(self, name, src, tgt_path, tgt, gt, rng, rotation, shift, family):
        """The source moved by a random motion, written under pairs/."""
        m = rigid(random_rotation(rng, rotation), rng.normal(size=3) * shift)
        path = os.path.join(self.root, "pairs", name + "_src.ply")
        moved = apply(m, src)
        write_ply(path, moved)
        self.add(name, path, moved, tgt_path, tgt, gt @ np.linalg.inv(m), family)

    def save(self):
        with open(os.path.join(self.root, "pairs.json"), "w") as f:
            json.dump({"kind": self.kind, "pairs": self.list}, f, indent=1)
        print(f"{self.root}: {len(self.list)} pairs")


def rgbd(data, out, rng):
    root = os.path.join(out, "rgbd")
    lines = open(os.path.join(data, "rgbd", "trajectory.log")).read().split("\n")
    poses = [np.array([[float(v) for v in lines[5 * i + 1 + r].split()] for r in range(4)]) for i in range(5)]
    frames, cols = [], []
    for i in range(5):
        d = np.asarray(o3d.io.read_image(os.path.join(data, "rgbd", "depth", f"{i:05d}.png"))).astype(np.float64)
        v, u = np.nonzero(d > 0)
        z = d[v, u] / 1000.0
        p = np.stack([(u - CX) * z / FX, (v - CY) * z / FY, z], 1)
        write_ply(scan_path(root, f"frame_{i}"), p)
        frames.append(p)
        cols.append(u)
    pairs = Pairs(root, "rgbd", 0.05)
    up = [0.0, -1.0, 0.0]  # camera y points down
    for i in range(5):
        for j in range(i + 1, 5):
            n = variants(f"frame_{i}", f"frame_{j}")
            if n == 0:
                continue
            pairs.split = split_of(f"frame_{i}", f"frame_{j}") if HELD_OUT else "all"
            gt = np.linalg.inv(poses[j]) @ poses[i]
            si, sj = scan_path(root, f"frame_{i}"), scan_path(root, f"frame_{j}")
            pairs.add(f"{i}-{j}", si, frames[i], sj, frames[j], gt, "consecutive")
            for k in range(n):
                tag = "" if n == 1 else str(k)
                pairs.moved(f"{i}-{j}_moved{tag}", frames[i], sj, frames[j], gt, rng, up, 1.0, "moved")
            for k in range(n):
                tag = "" if n == 1 else str(k)
                # Low overlap: the source keeps columns u < a, the target u > b (b < a).
                share = rng.uniform(0.15, 0.4)
                a = 640 / (2 - share)  # columns b..a shared: (a - b) / a = share
                b = 640 - a
                src = frames[i][cols[i] < a]
                tgt = frames[j][cols[j] > b]
                tp = os.path.join(root, "pairs", f"{i}-{j}_low{tag}_tgt.ply")
                write_ply(tp, tgt)
                pairs.moved(f"{i}-{j}_low{tag}", src, tp, tgt, gt, rng, up, 1.0, "low")
    pairs.save()


def kitti(data, out, rng):
    root = os.path.join(out, "kitti")
    scans = []
    for k in ["000000", "000001"]:
        p = np.fromfile(os.path.join(data, "kitti", "sequences_unknown", k + ".bin"), dtype=np.float32).reshape(-1, 4)[:, :3]
        p = p.astype(np.float64)
        dst = os.path.join(root, "scans", k + ".bin")
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        np.concatenate([p, np.zeros((len(p), 1))], 1).astype(np.float32).tofile(dst)
        scans.append(p)
    reg = o3d.pipelines.registration
    clouds = []
    for p in scans:
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(0.1)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=30))
        clouds.append(c)
    gt = np.eye(4)
    for dist in [1.0, 0.3, 0.1]:
        gt = reg.registration_icp(clouds[0], clouds[1], dist, gt, reg.TransformationEstimationPointToPlane(),
                                  reg.ICPConvergenceCriteria(max_iteration=100)).transformation
    pairs = Pairs(root, "kitti", 0.5)
    s0, s1 = os.path.join(root, "scans", "000000.bin"), os.path.join(root, "scans", "000001.bin")
    up = [0.0, 0.0, 1.0]
    pairs.add("0-1", s0, scans[0], s1, scans[1], gt, "consecutive")
    for k in range(5):
        pairs.moved(f"0-1_moved{k}", scans[0], s1, scans[1], gt, rng, up, 5.0, "moved")
    az = [np.degrees(np.arctan2(p[:, 1], p[:, 0])) % 360 for p in scans]
    for k in range(6):
        share = rng.uniform(0.15, 0.4)
        width = 360 / (2 - share)  # two sectors of this width sharing `share` of one
        a0 = rng.uniform(0, 360)
        b0 = (a0 + width * (1 - share)) % 360
        src = scans[0][((az[0] - a0) % 360) < width]
        tgt = scans[1][((az[1] - b0) % 360) < width]
        tp = os.path.join(root, "pairs", f"0-1_low{k}_tgt.ply")
        write_ply(tp, tgt)
        pairs.moved(f"0-1_low{k}", src, tp, tgt, gt, rng, up, 5.0, "low")
    pairs.save()


def objects(data, out, rng):
    root = os.path.join(out, "objects")
    pairs = Pairs(root, "objects", 0.0)
    meshes = []
    for f in sorted(glob.glob(os.path.join(data, "modelnet", "**", "*.off"), recursive=True)):
        name = os.path.splitext(os.path.basename(f))[0]
        mesh = o3d.io.read_triangle_mesh(f)
        o3d.utility.random.seed(int(rng.integers(1 << 30)))
        pcd = mesh.sample_points_uniformly(60000)
        pts = np.asarray(pcd.points)
        centre = pts.mean(0)
        size = np.linalg.norm(pts.max(0) - pts.min(0))
        views = []
        for k in range(3):
            d = rng.normal(size=3)
            cam = centre + 2.0 * size * d / np.linalg.norm(d)
            _, idx = pcd.hidden_point_removal(cam, 100.0 * size)
            v = pts[np.asarray(idx)]
            path = os.path.join(root, "scans", f"{name}_view{k}.ply")
            write_ply(path, v)
            views.append((path, v))
        pairs.radius = 0.02 * size
        for a in range(3):
            for b in range(a + 1, 3):
                pairs.moved(f"{name}_{a}-{b}", views[a][1], views[b][0], views[b][1], np.eye(4), rng, "any", 0.5 * size, "views")
        meshes.append((name, size, views))
    # Low overlap, drawn after every view so the scans and the pairs above do not depend on it:
    # of every two views of a mesh, the source keeps one side of a random plane, the target the
    # other side of a parallel one (as the rooms' column crops do), sharing 15-40 %.
    for name, size, views in meshes:
        pairs.radius = 0.02 * size
        for a in range(3):
            for b in range(a + 1, 3):
                src, tgt = low_overlap_crop(views[a][1], views[b][1], pairs.radius, rng)
                tp = os.path.join(root, "pairs", f"{name}_{a}-{b}_low_tgt.ply")
                write_ply(tp, tgt)
                pairs.moved(f"{name}_{a}-{b}_low", src, tp, tgt, np.eye(4), rng, "any", 0.5 * size, "low")
    pairs.save()


def low_overlap_crop(src, tgt, radius, rng, least=0.25):
    """Half-space crops of two views in one frame: the source keeps the points below a plane,
    the target those above a parallel one, the slab between them as wide as makes the overlap
    a target drawn in 15-40 % (by bisection on its width; the first direction that reaches
    it within 2 % and leaves each view at least `least` of its points)."""
    for _ in range(100):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        goal = rng.uniform(0.15, 0.4)
        us, ut = src @ n, tgt @ n
        u = np.concatenate([us, ut])
        lo_share, hi_share = 0.0, 1.0
        for _ in range(10):
            share = 0.5 * (lo_share + hi_share)
            hi, lo = np.quantile(u, 1 / (2 - share)), np.quantile(u, 1 - 1 / (2 - share))
            s, t = src[us < hi], tgt[ut > lo]
            if len(s) < least * len(src) or len(t) < least * len(tgt):
                break
            o = overlap_ratio(s, t, np.eye(4), radius)
            if abs(o - goal) < 0.02:
                return s, t
            lo_share, hi_share = (share, hi_share) if o < goal else (lo_share, share)
    raise RuntimeError("no plane leaves the two views a low overlap and a quarter of their points")


def range_scans(folder, out, rng):
    """Real range scans of one object (e.g. the Stanford 3D Scanning Repository's bunny), each
    in its scanner's frame. Ground truth between two scans: point-to-plane ICP from 120 starts
    (24 turns about y, the turntable's axis, by five tilts), kept only when the best fit is
    unique: at least twice the surface share of the best start that ends over 10 deg away."""
    root = os.path.join(out, "stanford")
    scans = []
    for f in sorted(glob.glob(os.path.join(folder, "*.ply"))):
        p = np.asarray(o3d.io.read_point_cloud(f).points, dtype=np.float64)
        name = os.path.splitext(os.path.basename(f))[0]
        dst = scan_path(root, name)
        write_ply(dst, p)
        scans.append((name, dst, p))
    size = max(np.linalg.norm(p.max(0) - p.min(0)) for _, _, p in scans)
    spacing = 0.004 * size
    pairs = Pairs(root, "objects", 0.02 * size)
    for a in range(len(scans)):
        for b in range(a + 1, len(scans)):
            (na, _, pa), (nb, path_b, pb) = scans[a], scans[b]
            n = 4 * variants(na, nb)
            if n == 0:
                continue
            pairs.split = split_of(na, nb) if HELD_OUT else "all"
            gt, fit, second = icp_truth(pa, pb, spacing)
            verdict = "kept" if fit >= 2 * second else "left out (not unique)"
            print(f"{na}-{nb}: surface share {fit:.3f}, next best {second:.3f}: {verdict}")
            if fit < 2 * second:
                continue
            for k in range(n):
                pairs.moved(f"{na}-{nb}_moved{k}", pa, path_b, pb, gt, rng, "any", 0.5 * size, "moved")
            for k in range(n):
                src, tgt = low_overlap_crop(apply(gt, pa), pb, pairs.radius, rng)
                tp = os.path.join(root, "pairs", f"{na}-{nb}_low{k}_tgt.ply")
                write_ply(tp, tgt)
                pairs.moved(f"{na}-{nb}_low{k}", src, tp, tgt, np.eye(4), rng, "any", 0.5 * size, "low")
    pairs.save()


def icp_truth(src, tgt, spacing, yaws=range(0, 360, 15), tilts=(-90, -45, 0, 45, 90)):
    """The best of the ICP runs (src into tgt) from every yaw about the turntable's axis by
    every tilt (120 by default), its surface share within two point spacings, and the share of
    the best run ending over 10 deg from it."""
    reg = o3d.pipelines.registration

    def cloud(p):
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(2 * spacing)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8 * spacing, max_nn=30))
        return c

    s, t = cloud(src), cloud(tgt)
    cs, ct = np.asarray(s.points).mean(0), np.asarray(t.points).mean(0)
    runs = []
    for yaw in yaws:
        for tilt in tilts:
            r = rotation_about([0, 1, 0], math.radians(yaw)) @ rotation_about([1, 0, 0], math.radians(tilt))
            m = rigid(r, ct - r @ cs)
            for d in (20, 8, 3):
                m = reg.registration_icp(s, t, d * spacing, m, reg.TransformationEstimationPointToPlane(),
                                         reg.ICPConvergenceCriteria(max_iteration=60)).transformation
            runs.append((reg.evaluate_registration(s, t, 2 * spacing, m).fitness, m))
    runs.sort(key=lambda x: -x[0])
    best = runs[0][1]

    def apart(m):
        c = (np.trace(m[:3, :3].T @ best[:3, :3]) - 1) / 2
        return math.degrees(math.acos(max(-1.0, min(1.0, c))))

    second = next((f for f, m in runs if apart(m) > 10), 0.0)
    return np.asarray(best), runs[0][0], second


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--data", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stanford", help="a folder of range scans of one object (PLY), for stanford/")
    ap.add_argument("--kinds", nargs="+", default=["rgbd", "kitti", "objects", "stanford"],
                    help="the folders to make (stanford needs --stanford)")
    ap.add_argument("--held-out", nargs="*", default=[], metavar="NAME",
                    help="scans (file stems) written to held-out/ instead of scans/")
    ap.add_argument("--variants", type=int, default=6,
                    help="moved and low-overlap pairs of each held-out scan pair (times 4 for stanford)")
    args = ap.parse_args()
    global VARIANTS
    HELD_OUT.update(args.held_out)
    VARIANTS = args.variants if args.held_out else 1
    rng = np.random.default_rng(args.seed)
    if "rgbd" in args.kinds:
        rgbd(args.data, args.out, rng)
    if "kitti" in args.kinds:
        kitti(args.data, args.out, rng)
    if "objects" in args.kinds:
        objects(args.data, args.out, rng)
    if args.stanford and "stanford" in args.kinds:
        range_scans(args.stanford, args.out, rng)


if __name__ == "__main__":
    main()
