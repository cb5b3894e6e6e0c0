"""Open3D's `VoxelBlockGrid` as the peer of the benchmarks (`bench integrate --peer open3d`,
`bench accuracy` method `open3d`): the classic TSDF fusion a user would otherwise pick, run on the
same frames in the same process.

Open3D (`open3d-cpu==0.19.0`) is a benchmark-only extra, never a runtime dependency: it is
imported here on first use, with a one-line error naming the package when it is missing.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np

from jointfusion_ros.core.frame import Frame

OPEN3D_PACKAGE = "open3d-cpu==0.19.0"


def _open3d():  # noqa: ANN202
    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError as exc:
        raise RuntimeError(f"the open3d peer needs {OPEN3D_PACKAGE} (a benchmark-only extra: pip install "
                           f"{OPEN3D_PACKAGE}): {exc}") from None
    return o3d, o3c


def require_open3d() -> None:
    """Raise RuntimeError (one line, naming the package) when Open3D cannot be imported."""
    _open3d()


class Open3dFusion:
    """Open3D's voxel-block TSDF fusion (projective, as our `classic_mode: projective` without the
    depth support filter), with colour.

    Args:
        voxel_size_m: voxel edge.
        truncation_m: TSDF truncation (Open3D's `trunc_voxel_multiplier` = truncation / voxel).
        max_depth_m: depths beyond are ignored.
        block_count: Open3D's hash map capacity in 8^3 blocks.
    """

    def __init__(self, voxel_size_m: float, truncation_m: float, max_depth_m: float,
                 block_count: int = 100_000) -> None:
        o3d, o3c = _open3d()
        self._o3d, self._o3c = o3d, o3c
        self.vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                                 attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                                 attr_channels=((1), (1), (3)), voxel_size=voxel_size_m,
                                                 block_resolution=8, block_count=block_count,
                                                 device=o3c.Device("CPU:0"))
        self.mult = truncation_m / voxel_size_m
        self.max_depth_m = max_depth_m

    def integrate(self, frame: Frame) -> float:
        """Fuse one frame (depth in metres, colour when it has one); returns the milliseconds."""
        o3d, o3c = self._o3d, self._o3c
        t0 = time.perf_counter()
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.depth_m.numpy(), dtype=np.float32)))
        rgb = frame.rgb.numpy() if frame.rgb is not None else np.zeros(frame.depth_m.shape + (3,), np.uint8)
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb.astype(np.float32) / 255.0)))
        K = o3c.Tensor(frame.K.numpy(), o3c.float64)
        extrinsic = o3c.Tensor(np.linalg.inv(frame.T_W_C.numpy()), o3c.float64)
        coords = self.vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1.0, self.max_depth_m, self.mult)
        self.vbg.integrate(coords, depth, color, K, K, extrinsic, 1.0, self.max_depth_m, self.mult)
        return 1000.0 * (time.perf_counter() - t0)

    def integrate_all(self, frames: Iterable[Frame]) -> list[float]:
        """Fuse frames in order; the milliseconds of each."""
        return [self.integrate(f) for f in frames]

    def mesh(self, weight_threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) float32 vertices and (F, 3) int32 faces of the zero level set where the weight is
        at least `weight_threshold` (our `min_weight`)."""
        mesh = self.vbg.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
        return (np.asarray(mesh.vertices, dtype=np.float32).reshape(-1, 3),
                np.asarray(mesh.triangles, dtype=np.int32).reshape(-1, 3))


__all__ = ["OPEN3D_PACKAGE", "Open3dFusion", "require_open3d"]
