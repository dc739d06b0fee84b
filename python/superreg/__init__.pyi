"""Type stubs of the superreg package (the native module `superreg._superreg`)."""

import os
from typing import Any, Dict, Optional, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, "os.PathLike[str]"]
_Points = npt.ArrayLike

def read_cloud(path: _Path) -> npt.NDArray[np.float64]:
    """Reads a point cloud file (PLY, PCD, XYZ / CSV / TXT, KITTI .bin, NPY, .pth, OFF sampled
    on its surface) as an (N, 3) float64 array. FileNotFoundError / OSError name the path;
    ValueError a malformed file, with the line or offset."""

class Registration:
    """The result of Model.register."""

    @property
    def transform(self) -> npt.NDArray[np.float64]:
        """The 4x4 transform taking the source onto the target."""
    @property
    def rotation(self) -> npt.NDArray[np.float64]:
        """Its 3x3 rotation."""
    @property
    def translation(self) -> npt.NDArray[np.float64]:
        """Its translation, shape (3,)."""
    @property
    def network_transform(self) -> npt.NDArray[np.float64]:
        """The network's estimate before any refinement, 4x4."""
    @property
    def confidence(self) -> float:
        """The probability that the result is right, 0 to 1."""
    @property
    def likely_wrong(self) -> bool:
        """The confidence is below 0.5."""
    @property
    def source_points(self) -> npt.NDArray[np.float64]:
        """The kept correspondences' source points, (K, 3)."""
    @property
    def target_points(self) -> npt.NDArray[np.float64]:
        """Their partners on the target, (K, 3)."""
    @property
    def weights(self) -> npt.NDArray[np.float64]:
        """The kept correspondences' weights, (K,)."""
    @property
    def icp_fitness(self) -> Optional[float]:
        """ICP's fitness, or None without refinement."""
    def to_dict(self) -> Dict[str, Any]:
        """Every figure, as `register --json` prints it."""

class Model:
    """A trained checkpoint, loaded once."""

    def __init__(self, checkpoint: _Path, precision: str = "f32") -> None:
        """Loads `checkpoint` (a run folder's best.ckpt or last.ckpt); `precision` is the
        matmuls' arithmetic: "f32", "bf16" (CPUs with AVX-512 BF16) or "f16" (GPU builds)."""
    @property
    def config(self) -> str:
        """The checkpoint's resolved config, as TOML text."""
    @property
    def path(self) -> str:
        """The checkpoint file."""
    def register(
        self,
        src: _Points,
        tgt: _Points,
        refine: Optional[str] = None,
        voxel: Optional[float] = None,
    ) -> Registration:
        """Registers src onto tgt ((N, 3) array-likes); refine="icp" refines by ICP (None: the
        checkpoint's [register] refine); voxel resamples both first, in their units. The GIL is
        released meanwhile. ValueError for arrays of the wrong shape, empty or without 3 finite
        points."""
    def map(
        self,
        folder: _Path,
        out: Optional[_Path] = None,
        sequential: bool = False,
        window: int = 5,
        all_pairs_up_to: int = 40,
        partners: int = 5,
        prune_distance: Optional[float] = None,
        refine: Optional[str] = None,
    ) -> Dict[str, Any]:
        """Maps the scans of `folder` into one cloud as the `map` binary does and returns
        poses.json's content (each scan's file, 4x4 pose into the map and group; each pair's
        status, confidence and residuals); with `out`, writes the binary's outputs there.
        ValueError for a folder without two readable scans or an `out` inside it."""

def map(
    folder: _Path,
    checkpoint: _Path,
    out: Optional[_Path] = None,
    **options: Any,
) -> Dict[str, Any]:
    """`Model(checkpoint).map(folder, out, **options)`."""

def train(
    config: Optional[_Path] = None,
    overrides: Optional[Dict[str, Any]] = None,
    out: Optional[_Path] = None,
    resume: Optional[_Path] = None,
    overwrite: bool = False,
) -> Dict[str, Any]:
    """Trains `config` into `out` (default runs/<config name>) with `overrides` as --set values
    ({"training.epochs": 3}); returns summary.json as a dict. `resume` continues a run folder,
    `overwrite` starts over in one. Ctrl-C writes last.ckpt and raises KeyboardInterrupt."""

def evaluate(
    config: Optional[_Path],
    checkpoint: _Path,
    overrides: Optional[Dict[str, Any]] = None,
    split: str = "test",
    out: Optional[_Path] = None,
) -> Dict[str, Any]:
    """Evaluates `checkpoint` on `config`'s benchmark (None: the checkpoint's own config) and
    returns report.json as a dict."""
