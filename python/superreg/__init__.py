"""superreg: learned point cloud registration (KPConv superpoints, a self/cross-attention
transformer, global-softmax matching, weighted Kabsch) in Rust, from Python.

    import superreg
    model = superreg.Model("runs/demo/best.ckpt")
    r = model.register(src, tgt)           # (N, 3) arrays of any float dtype and layout
    r.transform, r.confidence, r.likely_wrong

`map(folder, checkpoint)` maps a folder of scans into one cloud, as the `map` binary does.
`read_cloud(path)` reads every format the `inspect` binary reads; `train(config, ...)` and
`evaluate(config, checkpoint, ...)` run what the `train` and `eval` binaries run and return
their summary and report as dicts. The GIL is released while Rust computes.
"""

from ._superreg import Model, Registration, __version__, evaluate, read_cloud, train


def map(folder, checkpoint, out=None, **options):  # noqa: A001 (superreg.map, as the binary)
    """Maps a folder of scans into one cloud with a checkpoint, as the `map` binary does:
    `Model(checkpoint).map(folder, out, ...)` (see `Model.map` for the options). Returns the
    result as a dict (`poses.json`'s content); with `out`, writes the binary's outputs."""
    return Model(checkpoint).map(folder, out=out, **options)


__all__ = ["Model", "Registration", "read_cloud", "train", "evaluate", "map", "__version__"]
