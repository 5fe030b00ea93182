"""Loop closures offline, the way vpr_node makes them: `dad_ros eval --loops`.

The node's `PlaceRecognizer` (same weights, preprocessing, keyframe policy, candidate
selection and geometric verification as `vpr_node` with the given parameters) runs over the
evaluation traversals in order, into one fresh map, and what it would have published is scored
against the ground-truth poses of the frames with `dad_ros.eval.loops.scoring` / `loop_report`:

- *without verification*: the retrieval candidates (`~/candidates`; rank 1 is what an
  unverified `~/loop_closure` publishes), correct within `radius_m` of the true place;
- *with verification*: the verified edges (`~/loop_closure_edges`), correct only when their
  transform is within 0.5 m and 5 degrees of the true relative pose, and the verified
  `~/loop_closure` stream (rate-limited like the node's).

Verification needs metric depth and intrinsics on the frames: bags with a depth topic and
CameraInfo, or WildCross folders with depth and `params.yaml`. Frames without them are
recorded as unverifiable, as the node would.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from dad_ros.errors import ConfigError
from dad_ros.eval.loops.trajectory import Trajectory, pose_matrix
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.pipeline.node_config import NodeConfig
from dad_ros.util import atomic_write
from dad_ros.util.jsontypes import JsonObject
from dad_ros.verify.edge import LoopEdge

if TYPE_CHECKING:
    from dad_ros.data.frame import Frame
    from dad_ros.depth.settings import DepthSettings

#: Wraps a source's frames for display (a tqdm bar), labelled; yields them unchanged.
Progress = Callable[[Iterable['Frame'], str], Iterable['Frame']]


@dataclass
class LoopRun:
    """What the recognizer published over the traversals, with the ground truth of each node.

    Attributes:
        stamps, poses, ids: one entry per keyframe (ground-truth `T_world_base`, map id).
        candidates: every retrieval candidate (all ranks), as `~/candidates` rows.
        edges: the verified edges (`~/loop_closure_edges`).
        published: what `~/loop_closure` sent (verified when verifying, rate-limited).
        counts: frames read, keyframes, keyframes without ground truth or features, and the
            verification counters (`VerifyStats.snapshot`).

    """

    stamps: list[float] = field(default_factory=list)
    poses: list[npt.NDArray[np.float64]] = field(default_factory=list)
    ids: list[int] = field(default_factory=list)
    candidates: list[Candidate] = field(default_factory=list)
    edges: list[LoopEdge] = field(default_factory=list)
    published: list[Candidate] = field(default_factory=list)
    counts: JsonObject = field(default_factory=dict)

    def truth(self) -> Trajectory:
        """The keyframes as graph nodes with their ground-truth poses.

        Raises:
            ConfigError: keyframe stamps are not increasing (traversals overlap in time).

        """
        stamps = np.asarray(self.stamps, dtype=np.float64)
        if np.any(np.diff(stamps) <= 0):
            msg = ('the traversals overlap in time (keyframe stamps are not increasing): '
                   'evaluate loop closures on them one at a time')
            raise ConfigError(msg)
        return Trajectory.from_poses(stamps, np.array(self.poses).reshape(-1, 4, 4), self.ids)


def loop_config(config: NodeConfig, base: str, dad: str, map_dir: Path, device: str,
                depth: DepthSettings | None = None) -> NodeConfig:
    """The node settings of an offline run: given checkpoints, a fresh map, verification on.

    `verify` becomes 'on' unless the parameters say 'off' (offline there is no subscription to
    save: a teacher-only run is verified too). `depth` (`DepthSettings`) with source dav2 feeds
    the student as the node's `depth_source: dav2` does; verification keeps the frames' depth.
    """
    dav2 = depth if depth is not None and depth.is_dav2 else None
    return config.replace(
        base_checkpoint=base, dad_checkpoint=dad or '', map_path=str(map_dir), device=device,
        reset_map_on_start=False, insert_keyframes=True,
        verify='off' if config.verify == 'off' else 'on',
        # without DAv2 settings the parameters' own depth settings stay
        depth_source='dav2' if dav2 else config.depth_source,
        depth_checkpoint=dav2.checkpoint if dav2 else config.depth_checkpoint,
        depth_kind=(dav2.kind or 'auto') if dav2 else config.depth_kind,
        depth_metric_range_m=(dav2.max_depth or 0.0) if dav2 else config.depth_metric_range_m,
        depth_input_size=(dav2.input_size or 0) if dav2 else config.depth_input_size)


def run_loops(sources: Sequence[str | Path], config: NodeConfig, *, stride: int = 1,
              topics: dict[str, str | None] | None = None,
              progress: Progress | None = None) -> LoopRun:
    """Drive the node's recognizer over every frame source in order (one map, one session).

    The map at `config.map_dir` must not exist (a fresh run). Frames go through the node's
    keyframe policy; each keyframe is queried, verified, published (recorded here) and
    inserted exactly as the node's worker does.

    Raises:
        ConfigError: the map folder exists already.
        BagDataError: a source cannot be read.

    """
    from dad_ros.data import open_frames
    from dad_ros.pipeline.gate import KeyframePolicy
    from dad_ros.pipeline.recognizer import PlaceRecognizer

    if config.map_dir.exists():
        raise ConfigError(f'{config.map_dir} exists: loop evaluation starts from an empty map')
    topics = topics or {}
    run = LoopRun()
    frames_read = without_truth = 0
    recognizer = PlaceRecognizer.from_config(config)
    try:
        policy = KeyframePolicy(config.keyframe_min_interval_s, config.keyframe_min_distance_m)
        for source in sources:
            policy.reset()
            stream = open_frames(source, rgb_topic=topics.get('rgb'),
                                 depth_topic=topics.get('depth'),
                                 pose_topic=topics.get('pose'), every=stride)
            it = progress(stream, f'loops {Path(source).name}') if progress else stream
            for frame in it:
                frames_read += 1
                position = None if frame.pose is None else frame.pose.position
                if not policy.accept(frame.stamp, position):
                    continue
                query = recognizer.query(frame)
                run.candidates += query.candidates
                run.edges += query.edges
                loop = recognizer.loop_closure(query)
                if loop is not None:
                    run.published.append(loop)
                keyframe_id = recognizer.commit(query)
                if frame.pose is None or not frame.pose.is_finite() or keyframe_id is None:
                    without_truth += 1
                    continue
                run.stamps.append(float(frame.stamp))
                run.poses.append(pose_matrix(frame.pose))
                run.ids.append(int(keyframe_id))
        run.counts = {'frames': frames_read, 'keyframes': len(run.ids) + without_truth,
                      'keyframes_without_ground_truth': without_truth,
                      'verifying': recognizer.verifying}
        if recognizer.verifier is not None:
            run.counts['verification'] = recognizer.verifier.stats.snapshot()
    finally:
        recognizer.close()
    return run


def write_loop_files(run: LoopRun, out: Path) -> None:
    """The published loops as candidate_log records (`dad_ros posegraph` reads them)."""
    lines = []
    for c in run.candidates:
        row = {'query_stamp': c.query_stamp, 'match_stamp': c.match_stamp, 'score': c.score,
               'query_id': c.query_id, 'match_id': c.match_id,
               'match_session': c.match_session, 'rank': c.rank}
        lines.append(json.dumps({'topic': 'candidates', 'rows': [row]}))
    for c in run.published:
        lines.append(json.dumps({'topic': 'loop_closure', 'query_stamp': c.query_stamp,
                                 'match_stamp': c.match_stamp}))
    for e in run.edges:
        lines.append(json.dumps({'topic': 'loop_closure_edges', 'rows': [e.to_dict()]}))
    atomic_write(out / 'log.jsonl', ''.join(line + '\n' for line in lines))


def evaluate_loops(sources: Sequence[str | Path], config: NodeConfig, out: Path, *,
                   radius_m: float = 25.0, stride: int = 1,
                   topics: dict[str, str | None] | None = None, graph: bool = False,
                   progress: Progress | None = None,
                   ) -> JsonObject:
    """Run the recognizer, then score with `loop_report.write_report` into `out`.

    Writes table.md, results.json, loops.jsonl, pr_curve.png (+ trajectories.png with
    `graph`) and log.jsonl (what the node would have published); the map is `out/map`,
    replaced on every run.

    Returns:
        The results.json content, with the run's counts under 'run'.

    """
    from dad_ros.eval.loops import scoring as lp
    from dad_ros.eval.loops.report import write_report

    out.mkdir(parents=True, exist_ok=True)
    map_dir = out / 'map'
    if map_dir.exists():
        shutil.rmtree(map_dir)
    config = config.replace(map_path=str(map_dir))
    run = run_loops(sources, config, stride=stride, topics=topics, progress=progress)
    write_loop_files(run, out)
    if not run.ids:
        raise ConfigError('no keyframe has a ground-truth pose: loop closures cannot be scored')
    scoring = lp.ScoringConfig(radius_m=radius_m, exclude_recent_s=config.exclude_recent_s)
    sources_info = {'sources': [str(s) for s in sources], 'stride': stride,
                    'node_parameters': {k: (list(v) if isinstance(v, tuple) else v)
                                        for k, v in config.to_mapping().items()}}
    results = write_report(run.truth(), out, edges=run.edges if run.counts['verifying']
                           else None, candidates=run.candidates, published=run.published,
                           scoring=scoring, graph=graph, sources=sources_info)
    results['run'] = run.counts
    atomic_write(out / 'results.json', json.dumps(results, indent=2, default=str) + '\n')
    return results
