"""Geometric registration of two depth clouds seeded by the visual pose (RTAB-Map's Vis+ICP).

Forest trunks and ground are 3-D structure even where texture repeats; a visual pose that is
right brings the two depth clouds onto each other, one that is wrong does not. `register` runs
GICP (`small_gicp`, the `[dev]` extra for now; imported only here) from `T_match_query` on the
voxelised clouds and reports the refined pose with the evidence a gate can use: the fraction
of query voxels with a match-cloud neighbour within `max_distance_m` after alignment
(`overlap`) and the RMS of those distances. Not wired into `verify` yet: the map stores SIFT
features per keyframe, not clouds (docs/verify.md, issue 20).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np
import numpy.typing as npt

from dad_ros.data.frame import Intrinsics
from dad_ros.errors import DadRosError


class IcpUnavailableError(DadRosError):
    """small_gicp is not installed."""


@dataclass(frozen=True, eq=False)
class IcpResult:
    """The registered pose and how well the clouds agree there.

    Attributes:
        T_match_query: refined pose of the query camera in the match camera (optical frames).
        converged: GICP's own verdict.
        overlap: fraction of the query's voxels with a match voxel within max_distance_m.
        rms_m: RMS distance of those voxels to their nearest match voxel, metres.
        points: query voxels used.

    """

    T_match_query: npt.NDArray[np.float64]  # noqa: N815 (frame names are the point)
    converged: bool
    overlap: float
    rms_m: float
    points: int


def depth_cloud(depth: npt.ArrayLike, intrinsics: Intrinsics, max_depth_m: float = 20.0,
                stride: int = 2) -> npt.NDArray[np.float64]:
    """[N, 3] optical-frame points of every `stride`-th valid depth pixel within range."""
    d = np.asarray(depth, dtype=np.float64)[::stride, ::stride]
    v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]]
    u, v = u * stride, v * stride
    ok = np.isfinite(d) & (d > 0) & (d <= max_depth_m)
    z = d[ok]
    x = (u[ok] - intrinsics.cx) / intrinsics.fx * z
    y = (v[ok] - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=1)


def _require() -> ModuleType:
    try:
        import small_gicp  # type: ignore[import-not-found, import-untyped, unused-ignore]
    except ImportError:
        raise IcpUnavailableError('ICP needs small_gicp: pip install small_gicp') from None
    return small_gicp


def register(query_cloud: npt.ArrayLike, match_cloud: npt.ArrayLike, t_match_query: npt.ArrayLike,
             voxel_m: float = 0.1, max_distance_m: float = 0.3,
             iterations: int = 30) -> IcpResult:
    """GICP of the query cloud onto the match cloud from the visual pose."""
    sg = _require()
    target, target_tree = sg.preprocess_points(np.asarray(match_cloud, np.float64),
                                               downsampling_resolution=voxel_m)
    source, _ = sg.preprocess_points(np.asarray(query_cloud, np.float64),
                                     downsampling_resolution=voxel_m)
    result = sg.align(target, source, target_tree,
                      init_T_target_source=np.asarray(t_match_query, np.float64),
                      max_correspondence_distance=max_distance_m, max_iterations=iterations)
    t = np.asarray(result.T_target_source, dtype=np.float64)
    src = np.asarray(source.points())[:, :3]
    moved = src @ t[:3, :3].T + t[:3, 3]
    _, dist2 = target_tree.batch_nearest_neighbor_search(moved)
    d = np.sqrt(np.asarray(dist2, dtype=np.float64).ravel())
    close = d < max_distance_m
    rms = float(np.sqrt(np.mean(d[close] ** 2))) if close.any() else float('nan')
    return IcpResult(t, bool(result.converged), float(close.mean()) if len(d) else 0.0, rms,
                     len(d))
