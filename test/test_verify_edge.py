import numpy as np
import pytest

from dad_ros.util.se3 import make_transform, split_transform
from dad_ros.verify import EDGE_FIELDS, LoopEdge


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return make_transform(rng.normal(size=3) * 5, q / np.linalg.norm(q))


def test_edge_row_round_trip_and_gtsam_order() -> None:
    rng = np.random.default_rng(4)
    a = rng.normal(size=(6, 6))
    edge = LoopEdge(1.5, 0.25, 7, 3, _random_transform(rng), a @ a.T, 40, 90, 0.8, 0.02)
    row = edge.to_row()
    assert len(row) == len(EDGE_FIELDS) == 51
    back = LoopEdge.from_row(row)
    assert np.allclose(back.T_match_query, edge.T_match_query)
    assert np.allclose(back.covariance, edge.covariance)
    assert (back.query_id, back.match_id, back.inliers, back.matches) == (7, 3, 40, 90)
    assert LoopEdge.from_dict(edge.to_dict()).to_row() == pytest.approx(row)
    g = edge.gtsam_covariance()
    assert np.allclose(g[:3, :3], edge.covariance[3:, 3:])
    assert np.allclose(g[3:, :3], edge.covariance[:3, 3:])
    xyz, quat = split_transform(edge.T_match_query)
    assert row[4:11] == pytest.approx([*xyz, *quat])


def test_edge_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match='4x4'):
        LoopEdge(0, 0, 0, 0, np.eye(3), np.eye(6), 0, 0, 0, 0)
    with pytest.raises(ValueError, match='6x6'):
        LoopEdge(0, 0, 0, 0, np.eye(4), np.full((6, 6), np.nan), 0, 0, 0, 0)
