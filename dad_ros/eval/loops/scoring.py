"""Loop-closure scoring: precision, recall, precision-recall curves, max recall at 100 % precision.

Two kinds of published loops are judged against a ground-truth `Trajectory`:

- unverified **candidates** (`~/candidates` rows: a retrieval match and its cosine score) are
  correct when the two places lie within `radius_m` metres (25 m by default, WildCross's
  threshold);
- verified **edges** (`LoopEdge`, `~/loop_closure_edges`) are correct only when their
  `T_match_query` is within `max_translation_m` and `max_rotation_deg` of the true relative pose
  `inv(P_match) @ P_query` (base frame), because a back end trusts the transform, not the pair.

Recall's denominator is the set of **revisits**: query nodes that had a true match in the map
at that time, i.e. some node within `radius_m` metres that was inserted before the query (a
smaller keyframe id) and lies outside the node's recency window (same session and less than
`exclude_recent_s` seconds older). This is `dad_ros.mapping.metrics.revisit_queries`, the
definition the demo uses. Recall = revisits with at least one correct accepted loop / revisits,
for candidates and edges alike, so the two are comparable. The settings (`ScoringConfig`,
`EDGE_RANKINGS`) live in the numpy-free `dad_ros.eval.loops.settings` and are importable from here.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence, Set
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.posegraph import check_covariance
from dad_ros.eval.loops.settings import EDGE_RANKINGS, ScoringConfig
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.mapping.metrics import PrecisionRecall, revisit_queries
from dad_ros.util import jsonl
from dad_ros.util.jsontypes import JsonDict, JsonObject
from dad_ros.util.se3 import transform_error
from dad_ros.verify.edge import EDGE_FIELDS, LoopEdge

#: JSON-lines record topics (`dad_ros.ros.candidate_log`) that carry candidates and edges.
CANDIDATE_TOPIC = 'candidates'
EDGE_TOPIC = 'loop_closure_edges'
LOOP_TOPIC = 'loop_closure'
#: How a loop is judged: by its places' distance, or by its transform (edges only).
Verdict = Literal['place', 'pose']
VERDICTS: tuple[Verdict, ...] = ('place', 'pose')
#: Where a table row's loops came from.
LoopSource = Literal['candidates', 'published', 'edges']


@dataclass(frozen=True)
class JudgedLoop:
    """One published loop and its verdict.

    Attributes:
        query_row, match_row: the two ground-truth nodes (rows of the Trajectory).
        query_id, match_id: their ids (map keyframe ids when the nodes come from a map).
        value: what the loop is ranked by (retrieval score, or an edge's inlier count/score).
        correct: the verdict under the criterion the loop was judged by.
        distance_m: ground-truth distance between the two places.
        translation_error_m, rotation_error_deg: an edge's error against the true relative
            pose (NaN for candidates, which carry no transform).
        rank: the candidate's rank among its query's candidates (1 for edges).

    """

    query_row: int
    match_row: int
    query_id: int
    match_id: int
    value: float
    correct: bool
    distance_m: float
    translation_error_m: float = math.nan
    rotation_error_deg: float = math.nan
    rank: int = 1


# ------------------------------------------------------------------------------ reading files


def read_jsonl(path: str | Path) -> list[JsonDict]:
    """The objects of a JSON-lines file (blank lines skipped; `dad_ros.util.jsonl`).

    Raises:
        LoopDataError: the file is missing or unreadable, or a line is not a JSON object.

    """
    try:
        return jsonl.read_jsonl(path)
    except jsonl.JsonLineError as err:
        raise LoopDataError(str(err)) from None


def row_float(value: object) -> float:
    """`float(value)` of a JSON row's field; a list, object or null is a TypeError there too."""
    if not isinstance(value, str | int | float):
        raise TypeError(f'not a number: {value!r}')
    return float(value)


def row_int(value: object) -> int:
    """`int(value)` of a JSON row's field; a list, object or null is a TypeError there too."""
    if not isinstance(value, str | int | float):
        raise TypeError(f'not a number: {value!r}')
    return int(value)


def _numbers(row: object) -> Sequence[float]:
    """A bare edge row as `LoopEdge.from_row` takes it (which checks its length and values)."""
    if not isinstance(row, Sequence):
        raise TypeError(f'an edge row is a list of numbers, got {row!r}')
    return row


def _rows(records: Iterable[Mapping[str, object]], topic: str) -> Iterable[tuple[int, object]]:
    """(record number, row) of bare rows and of `{"topic": topic, "rows": [...]}` records."""
    for number, rec in enumerate(records, start=1):
        if 'topic' in rec:
            if rec['topic'] != topic:
                continue  # a candidate_log file also holds the other topics
            rows = rec.get('rows')
            if not isinstance(rows, list):
                raise LoopDataError(f'record {number}: topic {topic!r} without a rows list')
            for row in rows:
                yield number, row
        else:
            yield number, rec


def parse_candidates(records: Iterable[Mapping[str, object]], where: str = 'candidates'
                     ) -> list[Candidate]:
    """Candidates from `~/candidates` rows (bare, or inside candidate_log records).

    Bare edge objects (they have covariance fields) in the same file are not candidates and
    are skipped.

    Raises:
        LoopDataError: a row lacks a field or holds a non-number (names the record).

    """
    out = []
    for number, row in _rows(records, CANDIDATE_TOPIC):
        if isinstance(row, Mapping) and 'cov_00' in row:
            continue
        try:
            if not isinstance(row, Mapping):
                raise TypeError(f'not an object: {row!r}')
            out.append(Candidate(
                query_id=row_int(row['query_id']), query_stamp=row_float(row['query_stamp']),
                match_id=row_int(row['match_id']), match_stamp=row_float(row['match_stamp']),
                match_session=row_int(row.get('match_session', 0)),
                score=row_float(row['score']), rank=row_int(row.get('rank', 1))))
        except KeyError as err:
            raise LoopDataError(f'{where}: record {number}: candidate without {err}') from None
        except (TypeError, ValueError):
            raise LoopDataError(f'{where}: record {number}: candidate with a non-number '
                                f'field: {row}') from None
    return out


def parse_edges(records: Iterable[Mapping[str, object]], where: str = 'edges'
                ) -> list[LoopEdge]:
    """Edges from `LoopEdge.to_dict()` objects or 51-number rows (bare or in records).

    Raises:
        LoopDataError: a row lacks a field, has the wrong length, an invalid transform or a
            covariance that is not symmetric positive definite (a pose graph could not use it).

    """
    out = []
    for number, row in _rows(records, EDGE_TOPIC):
        try:
            edge = (LoopEdge.from_dict(row) if isinstance(row, Mapping)
                    else LoopEdge.from_row(_numbers(row)))
        except KeyError as err:
            raise LoopDataError(f'{where}: record {number}: edge without field {err} '
                                f'(fields: {", ".join(EDGE_FIELDS[:4])}, ...)') from None
        except (TypeError, ValueError) as err:
            raise LoopDataError(f'{where}: record {number}: {err}') from None
        check_covariance(edge.covariance, f'{where}: record {number}')
        out.append(edge)
    return out


def parse_loop_topic(records: Iterable[Mapping[str, object]], where: str = 'loops'
                     ) -> list[Candidate]:
    """What `~/loop_closure` published (LIO-SAM's `[t_query, t_match]`), from candidate_log.

    Records `{"topic": "loop_closure", "query_stamp": t, "match_stamp": t}`; they carry no ids
    or score, so each becomes a rank-1 candidate with ids -1 and score 1 (the scorer finds the
    nodes by stamp; the curve has one point).
    """
    out = []
    for number, rec in enumerate(records, start=1):
        if rec.get('topic') != LOOP_TOPIC:
            continue
        try:
            out.append(Candidate(query_id=-1, query_stamp=row_float(rec['query_stamp']),
                                 match_id=-1, match_stamp=row_float(rec['match_stamp']),
                                 match_session=0, score=1.0, rank=1))
        except (KeyError, TypeError, ValueError):
            raise LoopDataError(f'{where}: record {number}: a loop_closure record needs '
                                f'numeric query_stamp and match_stamp') from None
    return out


def read_candidates(path: str | Path) -> list[Candidate]:
    """Candidates of a JSON-lines file (see `parse_candidates`)."""
    return parse_candidates(read_jsonl(path), str(path))


def read_edges(path: str | Path) -> list[LoopEdge]:
    """Verified edges of a JSON-lines file (see `parse_edges`), or of a bag's typed topic.

    A bag (rosbag2 directory or .mcap) is read through its one
    `dad_ros_interfaces/msg/LoopClosureArray` topic (`dad_ros.eval.loops.loop_bag`).
    """
    from dad_ros.eval.loops.loop_bag import is_bag, read_loop_records

    if is_bag(path):
        return parse_edges([r.edge.to_dict() for r in read_loop_records(path)], str(path))
    return parse_edges(read_jsonl(path), str(path))


# ------------------------------------------------------------------------------------- judging


def revisits(truth: Trajectory, config: ScoringConfig) -> set[int]:
    """Ids of the nodes that had a true match in the map at their time (see module docstring)."""
    return revisit_queries(truth.ids.tolist(), truth.stamps.tolist(), truth.positions,
                           config.radius_m, config.exclude_recent_s,
                           sessions=truth.sessions.tolist())


def _ends(truth: Trajectory, query_stamps: Sequence[float], match_stamps: Sequence[float],
          tolerance: float, what: str) -> tuple[list[int], list[int]]:
    try:
        return truth.rows(query_stamps, tolerance), truth.rows(match_stamps, tolerance)
    except LoopDataError as err:
        raise LoopDataError(f'{what}: {err}') from None


def judge_candidates(candidates: Sequence[Candidate], truth: Trajectory,
                     config: ScoringConfig) -> list[JudgedLoop]:
    """Each candidate with its verdict: correct when its places lie within `radius_m`."""
    q_rows, m_rows = _ends(truth, [c.query_stamp for c in candidates],
                           [c.match_stamp for c in candidates], config.tolerance_s, 'candidate')
    out = []
    for cand, q, m in zip(candidates, q_rows, m_rows, strict=True):
        gap = float(np.linalg.norm(truth.positions[q] - truth.positions[m]))
        out.append(JudgedLoop(q, m, int(truth.ids[q]), int(truth.ids[m]), cand.score,
                              gap <= config.radius_m, gap, rank=cand.rank))
    return out


def judge_edges(edges: Sequence[LoopEdge], truth: Trajectory, config: ScoringConfig,
                criterion: str = 'pose', rank_by: str = 'inliers') -> list[JudgedLoop]:
    """Each verified edge with its verdict.

    Args:
        edges: the published edges.
        truth: ground-truth nodes.
        config: thresholds.
        criterion: 'pose' (transform within max_translation_m / max_rotation_deg of ground
            truth: what a back end needs) or 'place' (within radius_m, as for candidates).
        rank_by: 'inliers' or 'score' (the retrieval score the edge carries).

    """
    if criterion not in VERDICTS:
        raise LoopDataError(f"criterion must be 'pose' or 'place', not {criterion!r}")
    if rank_by not in EDGE_RANKINGS:
        raise LoopDataError(f'rank_by must be one of {EDGE_RANKINGS}, not {rank_by!r}')
    q_rows, m_rows = _ends(truth, [e.query_stamp for e in edges],
                           [e.match_stamp for e in edges], config.tolerance_s, 'edge')
    out = []
    for edge, q, m in zip(edges, q_rows, m_rows, strict=True):
        t_err, r_err = transform_error(edge.T_match_query, truth.relative(m, q))
        gap = float(np.linalg.norm(truth.positions[q] - truth.positions[m]))
        ok = t_err <= config.max_translation_m and r_err <= config.max_rotation_deg
        value = float(edge.inliers) if rank_by == 'inliers' else float(edge.score)
        out.append(JudgedLoop(q, m, int(truth.ids[q]), int(truth.ids[m]), value, ok, gap,
                              t_err, r_err))
    return out if criterion == 'pose' else by_place(out, config)


def by_place(judged: Sequence[JudgedLoop], config: ScoringConfig) -> list[JudgedLoop]:
    """The same judged loops with the place verdict (within radius_m): nothing is recomputed."""
    return [replace(j, correct=j.distance_m <= config.radius_m) for j in judged]


@dataclass(frozen=True)
class Judgement:
    """Every input loop judged once: the table rows and the pose graph's verdicts read it.

    Attributes:
        candidates: each candidate judged by place (None: no candidates given).
        published: each `~/loop_closure` loop judged by place (None: none given).
        edges: each verified edge judged by pose, ranked by `edge_ranking` (None: none).
        revisits: ids of the nodes that had a true match (the recall denominator).
        edge_ranking: 'inliers' or 'score'.

    """

    candidates: tuple[JudgedLoop, ...] | None
    published: tuple[JudgedLoop, ...] | None
    edges: tuple[JudgedLoop, ...] | None
    revisits: frozenset[int]
    edge_ranking: str = 'inliers'


def judge_loops(truth: Trajectory, config: ScoringConfig,
                candidates: Sequence[Candidate] | None = None,
                edges: Sequence[LoopEdge] | None = None,
                rank_edges_by: str = 'inliers',
                published: Sequence[Candidate] | None = None) -> Judgement:
    """Judge every candidate, published loop and edge once (see `score_loops` for the rows)."""
    return Judgement(
        None if candidates is None else tuple(judge_candidates(candidates, truth, config)),
        tuple(judge_candidates(published, truth, config)) if published else None,
        None if edges is None else tuple(judge_edges(edges, truth, config, 'pose',
                                                     rank_edges_by)),
        frozenset(revisits(truth, config)), rank_edges_by)


# ------------------------------------------------------------------------------------- metrics


def operating_point(judged: Sequence[JudgedLoop], revisit_ids: Iterable[int]) -> PrecisionRecall:
    """Precision of every judged loop and recall of the revisits at the published threshold."""
    revisit_set = {int(r) for r in revisit_ids}
    tp = sum(j.correct for j in judged)
    fp = len(judged) - tp
    hit = len({j.query_id for j in judged if j.correct} & revisit_set)
    return PrecisionRecall(
        precision=tp / len(judged) if judged else math.nan,
        recall=hit / len(revisit_set) if revisit_set else math.nan,
        true_positives=tp, false_positives=fp, revisits=len(revisit_set), detected=hit)


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall as the acceptance threshold sweeps down, one point per threshold.

    Attributes:
        thresholds: distinct ranking values, descending; point i accepts every loop whose
            value is >= thresholds[i] (ties are accepted together).
        precision: correct accepted / accepted.
        recall: revisits with a correct accepted loop / revisits (NaN without revisits).

    """

    thresholds: NDArray[np.float64]
    precision: NDArray[np.float64]
    recall: NDArray[np.float64]

    @property
    def max_recall_at_full_precision(self) -> float:
        """Highest recall of a threshold whose accepted loops are all correct (0 if none is)."""
        if len(self.thresholds) == 0 or np.all(np.isnan(self.recall)):
            return math.nan
        perfect = self.precision >= 1.0
        return float(np.max(self.recall[perfect])) if np.any(perfect) else 0.0

    @property
    def average_precision(self) -> float:
        """Precision averaged over the recall gained at each threshold (step integral)."""
        if len(self.thresholds) == 0 or np.all(np.isnan(self.recall)):
            return math.nan
        gained = np.diff(np.concatenate([[0.0], self.recall]))
        return float(np.sum(gained * self.precision))

    def as_dict(self) -> dict[str, list[float]]:
        """JSON-ready lists."""
        return {'thresholds': self.thresholds.tolist(), 'precision': self.precision.tolist(),
                'recall': self.recall.tolist()}


def pr_curve(judged: Sequence[JudgedLoop], revisit_ids: Iterable[int]) -> PRCurve:
    """The precision-recall curve of judged loops over their ranking value."""
    revisit_set = {int(r) for r in revisit_ids}
    values = np.array([j.value for j in judged], dtype=np.float64)
    order = np.argsort(-values, kind='stable')
    thresholds, precision, recall = [], [], []
    hits: set[int] = set()
    tp = 0
    for k, i in enumerate(order):
        loop = judged[int(i)]
        tp += int(loop.correct)
        if loop.correct and loop.query_id in revisit_set:
            hits.add(loop.query_id)
        last_of_tie = k + 1 == len(order) or values[order[k + 1]] != values[i]
        if last_of_tie:
            thresholds.append(float(values[i]))
            precision.append(tp / (k + 1))
            recall.append(len(hits) / len(revisit_set) if revisit_set else math.nan)
    return PRCurve(np.array(thresholds), np.array(precision), np.array(recall))


def best_f1_threshold(scores: Sequence[float], correct: Sequence[bool], revisits: int) -> float:
    """Score threshold with the best F1 of accepted best matches (ties: the higher threshold).

    `calibrate_min_score` picks the node's `min_score` this way (the demo: on a training
    traversal).

    Args:
        scores: each query frame's best-match score.
        correct: whether that best match lies within the true-positive distance.
        revisits: query frames that have a true match at all (the recall denominator).

    Raises:
        LoopDataError: no scores.

    """
    s = np.asarray(scores, dtype=np.float64)
    c = np.asarray(correct, dtype=bool)
    if len(s) == 0:
        raise LoopDataError('no scores to calibrate on')
    if s.shape != c.shape:
        raise LoopDataError(f'{s.size} scores but {c.size} correctness flags')
    order = np.argsort(-s, kind='stable')
    tp = np.cumsum(c[order])
    precision = tp / np.arange(1, len(s) + 1)
    recall = np.minimum(tp / max(int(revisits), 1), 1.0)
    f1 = np.where(tp > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
    best = int(np.argmax(f1))  # first maximum = highest threshold among ties
    return float(s[order[best]])


def keep_correct_threshold(scores: Sequence[float], correct: Sequence[bool],
                           keep: float) -> float:
    """The highest score threshold that still accepts `keep` of the correct best matches.

    For a node that verifies its candidates: verification supplies the precision, so the
    retrieval threshold should hand it (nearly) every match retrieval got right, not trade
    recall for precision as `best_f1_threshold` does.

    Args:
        scores: each query frame's best-match score.
        correct: whether that best match lies within the true-positive distance.
        keep: fraction of the correct best matches to accept, in (0, 1].

    Raises:
        LoopDataError: no correct best match, or `keep` outside (0, 1].

    """
    if not 0 < keep <= 1:
        raise LoopDataError(f'keep must be within (0, 1], got {keep}')
    s = np.asarray(scores, dtype=np.float64)
    c = np.asarray(correct, dtype=bool)
    if s.shape != c.shape:
        raise LoopDataError(f'{s.size} scores but {c.size} correctness flags')
    right = np.sort(s[c])[::-1]
    if len(right) == 0:
        raise LoopDataError('no correct best match to calibrate on')
    return float(right[math.ceil(keep * len(right)) - 1])


@dataclass(frozen=True)
class Calibration:
    """A `min_score` chosen on a traversal of known poses, and what it accepts there.

    Attributes:
        min_score: the score threshold with the best F1, or keeping a fraction of the correct
            best matches (see `calibrate_min_score`).
        frames_scored: frames that had an eligible older frame to match.
        revisits: frames with a true match among those (the recall denominator).
        accepted: best matches at or above `min_score`.
        correct: accepted best matches within the radius.
        precision: correct / accepted.
        recall: correct / revisits.

    """

    min_score: float
    frames_scored: int
    revisits: int
    accepted: int
    correct: int
    precision: float
    recall: float

    def as_dict(self) -> JsonObject:
        """JSON-ready fields (NaN as None)."""
        return {'min_score': self.min_score, 'frames_scored': self.frames_scored,
                'revisits': self.revisits, 'accepted': self.accepted, 'correct': self.correct,
                'precision': _json_float(self.precision), 'recall': _json_float(self.recall)}


#: Queries scored at once by `calibrate_min_score` (its memory is this many rows of N).
CALIBRATION_CHUNK = 1024


def calibrate_min_score(descriptors: ArrayLike, stamps: Sequence[float],
                        positions: ArrayLike, config: ScoringConfig,
                        keep_correct: float | None = None) -> Calibration:
    """Choose the node's `min_score` on one traversal with ground truth, as the node would match.

    Every frame is a query against the frames before it that lie outside the recency window
    (at least `exclude_recent_s` older, the node's rule); its best match is correct when the two
    lie within `radius_m`. The threshold with the best F1 of the accepted best matches
    (`best_f1_threshold`; recall over the frames with a true match, the revisits of
    `revisit_queries`) is the calibrated `min_score`; with `keep_correct`, the highest threshold
    that accepts that fraction of the correct best matches (`keep_correct_threshold`, for a
    verifying node). Use a traversal the node will not be judged on (the demo takes a training
    traversal).

    Args:
        descriptors: [N, D] unit descriptors, in time order.
        stamps: their stamps [N] (seconds, ascending).
        positions: their ground-truth positions [N, 3].
        config: radius_m and exclude_recent_s.
        keep_correct: None for the best F1; else the fraction of correct best matches kept.

    Raises:
        LoopDataError: shapes disagree, stamps descend, or no frame has an eligible older
            frame.

    """
    desc = np.asarray(descriptors, dtype=np.float64)
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    xyz = np.asarray(positions, dtype=np.float64)
    if desc.ndim != 2 or len(desc) != len(t) or xyz.shape != (len(t), 3):
        raise LoopDataError(f'calibration needs [N, D] descriptors, N stamps and [N, 3] '
                            f'positions, got {desc.shape}, {t.shape}, {xyz.shape}')
    # frames 0 .. limit[i]-1 were in the map and outside the window when frame i was queried
    if np.any(np.diff(t) < 0):
        raise LoopDataError('calibration needs stamps in ascending order')
    limit = np.minimum(np.searchsorted(t, t - config.exclude_recent_s, side='right'),
                       np.arange(len(t)))
    queries = np.flatnonzero(limit > 0)
    if len(queries) == 0:
        raise LoopDataError(f'no frame is {config.exclude_recent_s:g} s younger than another: '
                            'nothing to calibrate on')
    best = np.empty(len(queries), dtype=np.int64)
    scores = np.empty(len(queries))
    for start in range(0, len(queries), CALIBRATION_CHUNK):  # memory: chunk x N, not N x N
        q = queries[start:start + CALIBRATION_CHUNK]
        width = int(limit[q].max())
        sim = desc[q] @ desc[:width].T
        sim[np.arange(width)[None, :] >= limit[q][:, None]] = -np.inf
        best[start:start + len(q)] = np.argmax(sim, axis=1)
        scores[start:start + len(q)] = sim[np.arange(len(q)), best[start:start + len(q)]]
    correct = np.linalg.norm(xyz[best] - xyz[queries], axis=1) <= config.radius_m
    hits = revisit_queries(list(range(len(t))), t.tolist(), xyz, config.radius_m,
                           config.exclude_recent_s)
    threshold = best_f1_threshold(scores.tolist(), correct.tolist(), len(hits)) \
        if keep_correct is None else keep_correct_threshold(scores.tolist(), correct.tolist(),
                                                            keep_correct)
    accepted = scores >= threshold
    tp = int(np.sum(correct & accepted))
    return Calibration(threshold, len(queries), len(hits), int(accepted.sum()), tp,
                       tp / int(accepted.sum()) if accepted.any() else math.nan,
                       tp / len(hits) if hits else math.nan)


# ------------------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class LoopSet:
    """One row of the loop-closure table: a set of loops judged one way.

    Attributes:
        name: the row's label.
        criterion: what made a loop correct, in words.
        judged: the loops with their verdicts.
        point: precision and recall with every loop accepted.
        curve: the precision-recall curve over `ranked_by`.
        ranked_by: what the curve sweeps ('score', 'inliers' or 'none').
        source: where the loops came from ('candidates', 'published' or 'edges').
        judged_by: 'place' or 'pose' (the verdict `criterion` describes).

    """

    name: str
    criterion: str
    judged: tuple[JudgedLoop, ...]
    point: PrecisionRecall
    curve: PRCurve
    ranked_by: str
    source: LoopSource = 'candidates'
    judged_by: Verdict = 'place'

    def as_dict(self) -> JsonObject:
        """JSON-ready summary (the curve included)."""
        p = self.point
        return {'name': self.name, 'criterion': self.criterion, 'ranked_by': self.ranked_by,
                'published': len(self.judged), 'correct': p.true_positives,
                'wrong': p.false_positives, 'precision': _json_float(p.precision),
                'recall': _json_float(p.recall), 'revisits': p.revisits,
                'revisits_detected': p.detected,
                'max_recall_at_100p': _json_float(self.curve.max_recall_at_full_precision),
                'average_precision': _json_float(self.curve.average_precision),
                'curve': self.curve.as_dict()}


def _json_float(value: float) -> float | None:
    return None if math.isnan(value) else float(value)


def loop_set(name: str, criterion: str, judged: Sequence[JudgedLoop],
             revisit_ids: Set[int], ranked_by: str, *, source: LoopSource = 'candidates',
             judged_by: Verdict = 'place') -> LoopSet:
    """A table row of judged loops: its operating point and its curve."""
    return LoopSet(name, criterion, tuple(judged), operating_point(judged, revisit_ids),
                   pr_curve(judged, revisit_ids), ranked_by, source, judged_by)


def score_loops(truth: Trajectory, config: ScoringConfig,
                candidates: Sequence[Candidate] | None = None,
                edges: Sequence[LoopEdge] | None = None,
                rank_edges_by: str = 'inliers',
                published: Sequence[Candidate] | None = None) -> list[LoopSet]:
    """Every table row: candidates (rank 1, all ranks), `~/loop_closure`, edges (pose, place).

    Candidates are unverified retrieval results judged by place (within radius_m); the rank-1
    row is what `~/loop_closure` publishes without verification. `published` are the loops the
    node did publish on `~/loop_closure` (verified or not, as it ran), judged by place. Edges
    are judged by pose (the verdict that matters to a back end) and by place (to compare with
    candidates on equal terms). Same as `loop_sets(judge_loops(...), config)`.
    """
    return loop_sets(judge_loops(truth, config, candidates, edges, rank_edges_by, published),
                     config)


def loop_sets(judgement: Judgement, config: ScoringConfig) -> list[LoopSet]:
    """The table rows of loops judged once (see `score_loops`)."""
    place = f'place within {config.radius_m:g} m'
    pose = f'pose within {config.max_translation_m:g} m, {config.max_rotation_deg:g} deg'
    hits = judgement.revisits
    out = []
    if judgement.candidates is not None:
        judged = judgement.candidates
        out.append(loop_set('candidates, rank 1 (unverified)', place,
                            [j for j in judged if j.rank == 1], hits, 'score'))
        if any(j.rank != 1 for j in judged):
            out.append(loop_set('candidates, all ranks (unverified)', place, judged, hits,
                                'score'))
    if judgement.published:
        out.append(loop_set('~/loop_closure (published)', place, judgement.published, hits,
                            'none', source='published'))
    if judgement.edges is not None:
        ranking = judgement.edge_ranking
        out.append(loop_set('verified edges', pose, judgement.edges, hits, ranking,
                            source='edges', judged_by='pose'))
        out.append(loop_set('verified edges', place, by_place(judgement.edges, config), hits,
                            ranking, source='edges', judged_by='place'))
    return out


def _pct(value: float) -> str:
    return 'n/a' if math.isnan(value) else f'{100 * value:.1f}%'


def loops_table(sets: Sequence[LoopSet]) -> str:
    """The loop-closure table as GitHub Markdown."""
    header = ['loops', 'correct when', 'published', 'correct', 'precision',
              'recall (revisits)', 'max recall @100% P', 'AP']
    lines = ['| ' + ' | '.join(header) + ' |', '|' + ' --- |' * len(header)]
    for s in sets:
        p = s.point
        cells = [s.name, s.criterion, str(len(s.judged)), str(p.true_positives),
                 _pct(p.precision), f'{_pct(p.recall)} ({p.detected}/{p.revisits})',
                 _pct(s.curve.max_recall_at_full_precision), _pct(s.curve.average_precision)]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def plot_pr_curves(sets: Sequence[LoopSet], out: str | Path, title: str = '') -> Path:
    """Precision against recall for each loop set, as a PNG (written atomically).

    Each curve is drawn as steps over its thresholds; the marker is the published operating
    point (everything the node published accepted).
    """
    from dad_ros.util.figures import new_figure, save_figure

    fig = new_figure(figsize=(6.4, 5.0))
    ax = fig.subplots()
    for k, s in enumerate(sets):
        colour = f'C{k}'
        if len(s.curve.thresholds) and not np.all(np.isnan(s.curve.recall)):
            r = np.concatenate([[0.0], s.curve.recall])
            p = np.concatenate([[s.curve.precision[0]], s.curve.precision])
            label = (f'{s.name}, {s.criterion} (by {s.ranked_by}; max R@100P '
                     f'{_pct(s.curve.max_recall_at_full_precision)})')
            style = ':' if s.source == 'edges' and s.judged_by == 'place' else '-'
            ax.step(r, p, style, where='pre', color=colour, lw=1.5, label=label)
            ax.plot([s.point.recall], [s.point.precision], 'o', color=colour, ms=5)
    ax.set(xlabel='recall (revisits with a correct loop)',
           ylabel='precision (correct / accepted)', xlim=(0, 1.02), ylim=(0, 1.05),
           title=title or 'loop closures: precision-recall')
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc='lower left', fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out, dpi=110)
