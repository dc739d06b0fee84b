"""superreg: learned point cloud registration (KPConv superpoints, a self/cross-attention
transformer, global-softmax matching, weighted Kabsch) in Rust, from Python.

    import superreg
    model = superreg.Model("runs/demo/best.ckpt")
    r = model.register(src, tgt)           # (N, 3) arrays of any float dtype and layout
    r.transform, r.confidence, r.likely_wrong

`read_cloud(path)` reads every format the `inspect` binary reads; `train(config, ...)` and
`evaluate(config, checkpoint, ...)` run what the `train` and `eval` binaries run and return
their summary and report as dicts. The GIL is released while Rust computes.
"""

from ._superreg import Model, Registration, __version__, evaluate, read_cloud, train

__all__ = ["Model", "Registration", "read_cloud", "train", "evaluate", "__version__"]
