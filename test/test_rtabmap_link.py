"""The rtabmap_msgs/Link fields of a loop closure: ids by stamp, inv(T), moved information."""

from __future__ import annotations

import numpy as np
import pytest

from dad_ros.eval.loops.posegraph import reverse_measurement
from dad_ros.eval.loops.rtabmap_link import USER_CLOSURE, NodeIndex, rtabmap_link
from dad_ros.util.se3 import invert, make_transform, se3_exp, se3_log
from dad_ros.verify.edge import LoopEdge
from dad_ros.verify.loop_record import LoopRecord

Q_NS, M_NS = 1_766_380_000_123_456_789, 1_766_379_000_987_654_321


def _record(cov: np.ndarray) -> LoopRecord:
    t = make_transform([2.0, -1.0, 0.3], [0.1, -0.2, 0.3, 0.927])
    edge = LoopEdge(query_stamp=Q_NS / 1e9, match_stamp=M_NS / 1e9, query_id=9, match_id=3,
                    T_match_query=t, covariance=cov, inliers=50, matches=80, score=0.9, rms=1.0)
    return LoopRecord.from_edge(edge, Q_NS, M_NS)


def _covariance(seed: int = 0, scale: float = 1e-4) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(6, 6))
    return (a @ a.T + np.eye(6)) * scale


def _nodes() -> NodeIndex:
    # rtabmap's nodes: a few stamps around both ends, the right ones within 10 ms
    return NodeIndex([(M_NS - 400_000_000, 11), (M_NS + 9_000_000, 12), (Q_NS - 5_000_000, 40),
                      (Q_NS + 300_000_000, 41)], tolerance_ns=50_000_000)


def test_the_link_follows_the_recipe_of_docs_posegraph() -> None:
    cov = _covariance()
    record = _record(cov)
    link = rtabmap_link(record, _nodes())
    assert (link.from_id, link.to_id, link.type) == (40, 12, USER_CLOSURE)  # new -> old
    t_qm, cov_qm = reverse_measurement(record.edge.T_match_query, cov)
    np.testing.assert_allclose(link.transform, t_qm, atol=1e-12)
    np.testing.assert_allclose(link.transform, invert(record.edge.T_match_query), atol=1e-12)
    info = np.array(link.information).reshape(6, 6)
    np.testing.assert_allclose(info @ cov_qm, np.eye(6), atol=1e-8)
    np.testing.assert_allclose(info, info.T, rtol=1e-12)
    # the unmoved covariance gives another (wrong) information matrix
    assert not np.allclose(info, np.linalg.inv(cov), rtol=1e-3)


def test_the_information_is_that_of_the_reversed_edge_sampled() -> None:
    """Perturb the query as our covariance says; the reversed error spreads as the link says."""
    cov = _covariance(seed=1, scale=1e-5)
    record = _record(cov)
    t = record.edge.T_match_query
    info = np.array(rtabmap_link(record, _nodes()).information).reshape(6, 6)
    rng = np.random.default_rng(2)
    deltas = rng.multivariate_normal(np.zeros(6), cov, size=20_000)
    t_qm = invert(t)
    # inv(T Exp(d)) = T_qm Exp(e): e in the reversed edge's right-perturbation frame
    errors = np.array([se3_log(invert(t_qm) @ invert(t @ se3_exp(d))) for d in deltas])
    # whitened by the link's own covariance, the sampled errors are unit and uncorrelated
    w = np.linalg.inv(np.linalg.cholesky(np.linalg.inv(info)))
    np.testing.assert_allclose(np.cov((errors @ w.T).T), np.eye(6), atol=0.05)
    w_unmoved = np.linalg.inv(np.linalg.cholesky(cov))
    assert np.abs(np.cov((errors @ w_unmoved.T).T) - np.eye(6)).max() > 0.5


def test_a_stamp_rtabmap_did_not_keep_is_refused() -> None:
    nodes = NodeIndex([(Q_NS, 1)], tolerance_ns=10_000_000)
    assert nodes.node_at(Q_NS + 9_000_000) == 1
    with pytest.raises(KeyError, match='no RTAB-Map node within 0.01 s'):
        nodes.node_at(Q_NS + 11_000_000)
    with pytest.raises(KeyError):
        NodeIndex([]).node_at(Q_NS)
