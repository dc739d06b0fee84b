"""The superreg Python package against the CLI, on the real samples of the shared data folder
(`../shared/data` beside the project, or $SUPERREG_DATA; missing outside CI: skipped)."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import superreg

ROOT = pathlib.Path(__file__).resolve().parents[2]
DEMO = ROOT / "configs" / "demo.toml"
# The CLI the tests compare with, from the build `cargo test --release` left (CARGO_TARGET_DIR
# when the build was put elsewhere, as scripts/ci-clean-clone.sh does).
REGISTER = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release" / "register"
TINY = {
    "dataset.train_shapes": 6,
    "dataset.val_shapes": 2,
    "dataset.test_shapes": 3,
    "training.epochs": 2,
    "training.batch_size": 2,
    "model.architecture": ["simple", "resnetb_strided"],
    "model.first_feats_dim": 8,
    "model.d_model": 16,
    "model.heads": 2,
    "model.d_ff": 16,
    "model.transformer_layers": 1,
}


def shared_data():
    d = pathlib.Path(os.environ.get("SUPERREG_DATA", ROOT.parent / "shared" / "data"))
    if (d / "README.md").is_file():
        return d
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true but the shared sample data is missing at {d}")
    pytest.skip(f"shared sample data not found at {d}")


@pytest.fixture(scope="session")
def run(tmp_path_factory):
    """A tiny demo run trained from Python: (run folder, summary)."""
    out = tmp_path_factory.mktemp("run") / "tiny"
    summary = superreg.train(str(DEMO), overrides=TINY, out=str(out))
    return out, summary


def test_train_and_evaluate_return_the_summary_and_the_report(run):
    out, summary = run
    assert summary["trained"]["pairs"] == 3
    assert 0.0 <= summary["trained"]["success_rate"] <= 1.0
    assert json.loads((out / "summary.json").read_text()) == summary
    report = superreg.evaluate(str(out / "config.toml"), str(out / "best.ckpt"), out=str(out / "eval"))
    # The pipeline's figures are register's, as the end of training scored the test pairs
    # through register; the pair loop's are the summary's own.
    assert report["summary"]["success_rate"] == summary["confidence"]["register"]["success_rate"]
    assert report["pair_loop"]["success_rate"] == summary["trained"]["success_rate"]
    assert json.loads((out / "eval" / "report.json").read_text()) == report
    with pytest.raises(ValueError, match="already holds a run"):
        superreg.train(str(DEMO), overrides=TINY, out=str(out))
    with pytest.raises(ValueError, match="epochz"):
        superreg.train(str(DEMO), overrides={"training.epochz": 3}, out=str(out / "bad"))
    with pytest.raises(ValueError, match="split"):
        superreg.evaluate(None, str(out / "best.ckpt"), split="train")


def cli(src, tgt, ckpt):
    p = subprocess.run([str(REGISTER), str(src), str(tgt), "--checkpoint", str(ckpt), "--json"],
                       check=True, capture_output=True, text=True)
    return json.loads(p.stdout)


def test_register_equals_the_cli_on_real_files(run, tmp_path):
    data = shared_data()
    out, _ = run
    ckpt = out / "best.ckpt"
    model = superreg.Model(str(ckpt))
    assert "[model]" in model.config
    for src, tgt in [
        (data / "modelnet/ModelNet40/desk/test/desk_0201.off", data / "modelnet/ModelNet40/monitor/test/monitor_0466.off"),
        (data / "3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth", data / "3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth"),
    ]:
        a, b = superreg.read_cloud(str(src)), superreg.read_cloud(str(tgt))
        assert a.ndim == 2 and a.shape[1] == 3 and a.dtype == np.float64
        r = model.register(a, b)
        want = cli(src, tgt, ckpt)
        np.testing.assert_allclose(r.transform, np.array(want["transform"]), atol=1e-9)
        assert r.confidence == pytest.approx(want["confidence"])
        assert r.to_dict()["evidence"] == want["evidence"]
        np.testing.assert_allclose(r.rotation, r.transform[:3, :3])
        np.testing.assert_allclose(r.translation, r.transform[:3, 3])
        k = want["correspondences"]
        assert r.source_points.shape == (k, 3) and r.target_points.shape == (k, 3) and r.weights.shape == (k,)


MAP = REGISTER.with_name("map")


def test_map_equals_the_cli(run, tmp_path):
    """`superreg.map` on a folder of three scans gives the `map` binary's poses and edges; a
    folder of one scan and an output inside the folder raise ValueError."""
    data = shared_data()
    out, _ = run
    ckpt = out / "best.ckpt"
    scans = tmp_path / "scans"
    scans.mkdir()
    desk = superreg.read_cloud(str(data / "modelnet/ModelNet40/desk/test/desk_0201.off"))[::40]
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for k, pts in enumerate([desk, desk @ turn.T, desk + 0.1]):
        np.savetxt(scans / f"scan_{k}.xyz", pts)
    got = superreg.map(str(scans), str(ckpt), out=str(tmp_path / "py-map"))
    subprocess.run([str(MAP), str(scans), "--checkpoint", str(ckpt), "--out", str(tmp_path / "cli-map")],
                   check=True, capture_output=True)
    want = json.loads((tmp_path / "cli-map" / "poses.json").read_text())
    assert [s["file"] for s in got["scans"]] == ["scan_0.xyz", "scan_1.xyz", "scan_2.xyz"]
    for a, b in zip(got["scans"], want["scans"]):
        np.testing.assert_allclose(np.array(a["pose"]), np.array(b["pose"]), atol=1e-9)
        assert a["group"] == b["group"]
    assert [e["status"] for e in got["edges"]] == [e["status"] for e in want["edges"]]
    assert (tmp_path / "py-map" / "trajectory.log").is_file()
    lone = tmp_path / "lone"
    lone.mkdir()
    np.savetxt(lone / "only.xyz", desk)
    with pytest.raises(ValueError, match="at least two readable scans"):
        superreg.map(str(lone), str(ckpt))
    with pytest.raises(ValueError, match="inside the scans' folder"):
        superreg.map(str(scans), str(ckpt), out=str(scans / "out"))


def test_every_array_layout_gives_the_same_result(run):
    data = shared_data()
    out, _ = run
    model = superreg.Model(str(out / "best.ckpt"))
    src = superreg.read_cloud(str(data / "modelnet/ModelNet40/desk/test/desk_0201.off"))[:5000]
    tgt = src @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) + 0.1
    base = model.register(src, tgt).transform
    wide = np.zeros((len(src), 5))
    wide[:, 1:4] = src
    padded = np.zeros((2 * len(src), 3))
    padded[::2] = src
    for layout in [
        src.astype(np.float32),
        np.asfortranarray(src),
        np.asfortranarray(src.astype(np.float32)),
        wide[:, 1:4],  # a strided column view, as np.asarray(pcd.points)[:, :3] can be
        padded[::2],  # a strided row view
        src.tolist(),
    ]:
        np.testing.assert_allclose(model.register(layout, tgt).transform, base, atol=1e-6)


def test_bad_input_raises_python_exceptions(run, tmp_path):
    out, _ = run
    model = superreg.Model(str(out / "best.ckpt"))
    good = np.random.default_rng(0).random((100, 3))
    for bad, match in [
        (np.zeros((5, 2)), "shape"),
        (np.zeros((0, 3)), "at least 3"),
        (np.full((10, 3), np.nan), "0 finite points"),
        (np.zeros(9), "shape"),
    ]:
        with pytest.raises(ValueError, match=match):
            model.register(bad, good)
    with pytest.raises(ValueError):
        model.register([["a", "b", "c"]] * 4, good)
    # Numbers the computation cannot hold: past f32's range, or squares that overflow it.
    for scale in [1e39, 1e30]:
        with pytest.raises(ValueError, match="f32"):
            model.register(good * scale, good)
    with pytest.raises((TypeError, ValueError)):
        model.register(good.astype(np.complex128), good)
    # Dropped rows are said, never silent; integer and boolean dtypes are numbers like any.
    holes = good.copy()
    holes[::10] = np.inf
    with pytest.warns(UserWarning, match="10 of 100 rows"):
        model.register(holes, good)
    assert model.register((good * 1000).astype(np.int64), (good * 1000).astype(np.int32)).transform.shape == (4, 4)
    with pytest.raises(ValueError, match="refine"):
        model.register(good, good, refine="bogus")
    with pytest.raises(ValueError, match="voxel"):
        model.register(good, good, voxel=float("nan"))
    missing = tmp_path / "missing.ply"
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        superreg.read_cloud(str(missing))
    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        superreg.Model(str(tmp_path / "nope.ckpt"))
    broken = tmp_path / "broken.ply"
    broken.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n")
    with pytest.raises(ValueError, match="broken.ply"):
        superreg.read_cloud(str(broken))
    with pytest.raises(ValueError, match="not a superreg checkpoint"):
        superreg.Model(str(broken))
    with pytest.raises(ValueError, match="precision"):
        superreg.Model(str(out / "best.ckpt"), precision="f8")


def test_threads_register_at_once(run):
    """Two threads registering at the same time (the GIL is released while Rust computes):
    they finish, with the results of one thread alone. The times are printed, not asserted."""
    data = shared_data()
    out, _ = run
    model = superreg.Model(str(out / "best.ckpt"))
    frag = superreg.read_cloud(str(data / "3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth"))
    pairs = [(frag, frag), (frag[::2], frag)]
    t0 = time.perf_counter()
    alone = [model.register(a, b).transform for a, b in pairs]
    serial = time.perf_counter() - t0
    results = [None, None]

    def work(i):
        results[i] = model.register(*pairs[i]).transform

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    together = time.perf_counter() - t0
    assert not any(t.is_alive() for t in threads), "a deadlock"
    for a, b in zip(alone, results):
        np.testing.assert_allclose(a, b, atol=1e-9)
    print(f"two registrations: one after the other {serial:.2f} s, in two threads {together:.2f} s")


def test_ctrl_c_leaves_a_resumable_run(tmp_path):
    """SIGINT to a Python process training: KeyboardInterrupt with the resume advice, last.ckpt
    written; resuming from Python ends the run with the uninterrupted run's metrics."""
    sets = dict(TINY, **{"dataset.train_shapes": 200})
    full, part = tmp_path / "full", tmp_path / "part"
    superreg.train(str(DEMO), overrides=sets, out=str(full))
    script = (
        "import sys, superreg\n"
        "try:\n"
        f"    superreg.train({str(DEMO)!r}, overrides={sets!r}, out={str(part)!r})\n"
        "except KeyboardInterrupt as e:\n"
        "    print('INTERRUPTED', e)\n"
        "    sys.exit(3)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = part / "metrics.jsonl"
    deadline = time.time() + 120
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
        assert time.time() < deadline and p.poll() is None, "the run did not start"
        time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 3, stderr
    assert "INTERRUPTED" in stdout and "train --resume" in stdout, stdout
    assert (part / "last.ckpt").is_file()
    done = len(metrics.read_text().splitlines())
    assert 3 <= done < 200
    superreg.train(resume=str(part))
    # Equal to the uninterrupted run's, line by line, but for the steps' wall times.
    def lines(path):
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        for row in rows:
            row.pop("seconds", None)
        return rows

    assert lines(metrics) == lines(full / "metrics.jsonl")
