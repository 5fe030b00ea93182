"""Place recognition for one robot: frame -> descriptor -> map query -> candidates -> insert.

This is the whole pipeline the ROS node runs, without ROS, so tests, benchmarks and offline tools
drive exactly the same code, and every decision the node makes lives here:

* `dad_ros.pipeline.gate.KeyframeGate` (the node's subscription side): which incoming frame
  becomes a keyframe (`KeyframePolicy`), which odometry pose it gets (`OdometryCache`), and
  when time jumped back (a looped bag) so keyframing starts afresh.
* `PlaceRecognizer` (the node's worker side): whether a frame's depth is usable or falls back
  to the RGB teacher, the descriptor, candidate selection, geometric verification of the
  candidates (`dad_ros.verify.step.LoopVerifier`: features per keyframe, stored with it; verified
  loops as `LoopEdge`s), which loop goes out as the rate-limited loop closure, and the insert.

The order per keyframe matters: the map is queried *before* the keyframe is inserted (a
keyframe never matches itself), candidates are verified inside `query`, candidates and edges
are published by the caller between `query` and `commit`, and `commit` makes the keyframe and
its features durable in one transaction.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from dad_ros.errors import ImageFormatError, MapError
from dad_ros.pipeline.assemble import (
    Log,
    RecognizerClass,
    assemble_recognizer,
    selector_config,
    step_config,
)
from dad_ros.pipeline.fleet import cross_robot_candidates, start_fleet_link
from dad_ros.pipeline.gate import KeyframePolicy
from dad_ros.pipeline.node_config import NodeConfig

if TYPE_CHECKING:
    import torch

    from dad_ros.data.frame import Frame, Pose
    from dad_ros.frames.cache import DepthSource
    from dad_ros.mapping.backend import MapBackend
    from dad_ros.mapping.fleet_link import FleetLink
    from dad_ros.mapping.loop_closure import Candidate, CandidateSelector
    from dad_ros.model.dad import DadModel
    from dad_ros.model.preprocess import Preprocessor
    from dad_ros.model.runtime import Encoder
    from dad_ros.verify.edge import LoopEdge
    from dad_ros.verify.features import Features
    from dad_ros.verify.step import LoopCheck, LoopVerifier

#: Depth in metres, float32 [H, W] (NaN or <= 0: no measurement).
Depth = NDArray[np.float32]


@dataclass
class Query:
    """One keyframe's result: its descriptor, the accepted candidates and timings (s).

    `kind` is 'student' or 'teacher'; `fallback` is True when a depth-using recognizer had to
    use the teacher for this frame (no usable depth, `teacher_without_depth`). With
    verification on, `features` are the keyframe's local features (None when it has no depth
    or intrinsics; stored by `commit`) and `verification` the verdict on the candidates.
    """

    stamp: float
    pose: Pose | None
    frame_id: str
    descriptor: NDArray[np.float32]
    kind: str
    candidates: list[Candidate]
    match_poses: dict[int, Pose | None] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    keyframe_id: int | None = None
    fallback: bool = False
    features: Features | None = None
    verification: LoopCheck[Candidate] | None = None
    #: More named blobs `commit` stores with the keyframe (the node: its exact stamp).
    attachments: dict[str, bytes] = field(default_factory=dict)
    #: Other robots' keyframes from the fleet sync's codes (unverified; their own topic).
    fleet_candidates: list[Candidate] = field(default_factory=list)

    @property
    def edges(self) -> list[LoopEdge]:
        """The verified loop edges to publish (none without verification)."""
        return [] if self.verification is None else self.verification.edges

    def located_matches(self) -> list[tuple[Candidate, Pose]]:
        """The candidates whose map keyframe has a stored pose, best first."""
        out = []
        for candidate in self.candidates:
            pose = self.match_poses.get(candidate.match_id)
            if pose is not None:
                out.append((candidate, pose))
        return out


class PlaceRecognizer:
    """Encoder + descriptor map + candidate selector + verifier, one keyframe at a time.

    Build it with `from_config` (loads the checkpoints and opens the map) or inject the parts.
    Descriptors come from `encoder` (`dad_ros.model.runtime.Encoder`), by default one built
    for `model` at the config's `precision` and `backend`; the map's fingerprint leaves both
    out, since every precision's descriptors agree within the bound docs/model.md measures.
    `verify` (default: `config.verifies`) switches geometric verification on or off; offline
    tools may verify with teacher descriptors as long as their frames carry depth.
    Not thread-safe: one thread (the node's worker) owns an instance.
    """

    def __init__(self, model: DadModel, preprocessor: Preprocessor,
                 descriptor_map: MapBackend, config: NodeConfig,
                 device: str | torch.device = 'cpu', use_depth: bool | None = None,
                 depth_provider: DepthSource | None = None, verify: bool | None = None,
                 encoder: Encoder | None = None) -> None:
        if encoder is None and model is not None:
            from dad_ros.model.runtime import Encoder

            encoder = Encoder(model, precision=config.precision, backend=config.backend,
                              num_threads=config.num_threads,
                              providers=config.ort_providers)
        #: The fp32 model; None where the encoder computes with its own copy (torch bf16),
        #: so a node does not hold the weights twice.
        self.model: DadModel | None = None if encoder is not None and encoder.holds_copy \
            else model
        #: Runs the network: teacher and student descriptors at the chosen precision.
        self.encoder = encoder
        self.preprocessor = preprocessor
        self.map: MapBackend | None = descriptor_map
        self.device = device
        self.use_depth = config.use_depth if use_depth is None else use_depth
        #: Computes a frame's depth from its RGB (depth_source dav2); None: the frame's own.
        self.depth_provider = depth_provider
        #: Start-up notes for the user (the node logs them as warnings).
        self.notes: list[str] = []
        self.config = config
        self.selector = self._make_selector(config)
        self.verifier: LoopVerifier | None = None
        if config.verifies if verify is None else verify:
            from dad_ros.verify.step import LoopVerifier

            self.verifier = LoopVerifier(step_config(config))
        self._last_loop_stamp: float | None = None
        self._epoch = 0
        #: The fleet sync thread (`fleet_uri`), started by `start_fleet`; None: no sync.
        self.fleet: FleetLink | None = None

    @property
    def verifying(self) -> bool:
        """Whether candidates are geometrically verified before they are published."""
        return self.verifier is not None

    # Construction ------------------------------------------------------------------------

    @classmethod
    def from_config(cls, config: NodeConfig, log: Log | None = None) -> PlaceRecognizer:
        """Load the SALAD (+ DAD) weights, build the preprocessing and open the map.

        The composition root is `dad_ros.pipeline.assemble.assemble_recognizer`; see there.
        """
        factory: RecognizerClass[PlaceRecognizer] = cls  # a subclass builds itself
        return assemble_recognizer(config, factory, log)

    def start_fleet(self, log: Log | None = None) -> None:
        """Start the fleet sync thread when `fleet_uri` is set (once; `close` stops it)."""
        if self.fleet is None:
            self.fleet = start_fleet_link(self.config, self._open_map(),
                                          log or (lambda text: None))

    def _make_selector(self, config: NodeConfig) -> CandidateSelector:
        from dad_ros.mapping.loop_closure import CandidateSelector

        dmap = self._open_map()
        return CandidateSelector(selector_config(config), session=dmap.session,
                                 robot=dmap.robot)

    def update(self, config: NodeConfig) -> None:
        """Take new settings (the node's dynamic parameters)."""
        old, self.config = self.config, config
        if self.verifier is not None and step_config(config) != step_config(old):
            self.verifier.update(step_config(config))
        if selector_config(config) == selector_config(old):
            return
        if config.match_consistency_frames == old.match_consistency_frames:
            self.selector.config = selector_config(config)  # keeps the travelled path
        else:
            self.selector = self._make_selector(config)

    # Per keyframe ------------------------------------------------------------------------

    def prepare_depth(self, decode: Callable[[], Depth], rgb_shape: tuple[int, ...],
                      ) -> Depth | None:
        """Depth in metres for the encoder, or None to use the teacher for this frame.

        `decode` turns the message into metres (it may raise ImageFormatError). Depth that
        cannot be used (undecodable, another size than the RGB image, every pixel invalid)
        falls back to the teacher with `teacher_without_depth`, else raises. A recognizer that
        does not encode this depth (teacher descriptors, or DAv2 depth for the student: the
        topic's depth is only for verification) returns None instead: the keyframe is kept, it
        just cannot be verified. `depth_scale` is applied to
        usable depth.

        Raises:
            ImageFormatError: unusable depth without the teacher fallback.

        """
        config = self.config
        try:
            depth = decode()
        except ImageFormatError as err:
            problem = str(err)
        else:
            problem = ''
            if depth.shape != tuple(rgb_shape):
                problem = (f'depth is {depth.shape[1]}x{depth.shape[0]} but RGB on '
                           f'{config.rgb_topic} is {rgb_shape[1]}x{rgb_shape[0]}; register '
                           'depth to the colour camera')
            elif not np.any(np.isfinite(depth) & (depth > 0)):
                problem = 'every depth pixel is invalid (0, NaN or negative)'
        if problem:
            if config.teacher_without_depth or not self.use_depth or self.depth_provider:
                return None
            raise ImageFormatError(problem)
        if config.depth_scale != 1.0:
            depth = depth * np.float32(config.depth_scale)
        return depth

    def loop_candidates(self, query: Query) -> list[Candidate]:
        """What `~/loop_closure` may carry for this query, best first.

        With verification: the verified candidates (and the unverifiable ones passed through
        with `verify_unverifiable: pass`); without: every retrieval candidate.
        """
        if query.verification is not None:
            return query.verification.loops
        return query.candidates

    def loop_closure(self, query: Query, epoch: int = 0) -> Candidate | None:
        """The candidate to send as ~/loop_closure for this query, or None (rate limit).

        The best of `loop_candidates`, at most one per `loop_closure_min_period_s` of query
        time (LIO-SAM consumes about 1 Hz); a stamp earlier than the last one, or a new `epoch`
        of the gate (the input restarted), starts the timeline afresh. Calling it records the
        loop closure as sent.
        """
        if epoch != self._epoch:
            self._epoch = epoch
            self._last_loop_stamp = None
        # LIO-SAM's [t_query, t_match] cannot name another robot: those go to their own topic
        loops = [c for c in self.loop_candidates(query) if not c.cross_robot]
        if not loops:
            return None
        last = self._last_loop_stamp
        if (last is not None and query.stamp - last < self.config.loop_closure_min_period_s
                and query.stamp >= last):
            return None
        self._last_loop_stamp = query.stamp
        return loops[0]

    def frame_depth(self, frame: Frame) -> Depth | None:
        """The depth the student gets for a frame: the depth provider's, else the frame's own.

        Provider depth without a valid pixel falls back to the teacher with
        `teacher_without_depth`, else raises.

        Raises:
            ImageFormatError: the provider's depth has no valid pixel (no fallback).

        """
        if not self.use_depth:
            return None
        if self.depth_provider is None:
            return frame.depth
        depth = self.depth_provider(frame)
        if depth is None or not np.any(np.isfinite(depth) & (depth > 0)):
            if self.config.teacher_without_depth:
                return None
            msg = f'the depth model gave no valid depth pixel for the frame at {frame.stamp:.3f}'
            raise ImageFormatError(msg)
        return depth

    def encode(self, frame: Frame) -> tuple[NDArray[np.float32], str]:
        """Descriptor of one frame and which one it is ('student' z_s or 'teacher' z_t).

        Raises:
            ImageFormatError: the frame cannot be used (no depth while depth is required,
                RGB and depth of different sizes, bad arrays).

        """
        return self._describe(frame, self.frame_depth(frame))

    def _describe(self, frame: Frame, depth: Depth | None,
                  ) -> tuple[NDArray[np.float32], str]:
        import torch

        if self.use_depth and depth is None and not self.config.teacher_without_depth:
            raise ImageFormatError(f'{self.config.depth_topic}: frame at {frame.stamp:.3f} has '
                                   'no depth')
        encoder = self.encoder
        assert encoder is not None, 'a recognizer without a model cannot encode'
        with torch.inference_mode():
            rgb = self.preprocessor.rgb(frame.rgb)[None]
            if depth is not None:
                z = encoder.student(rgb, self.preprocessor.depth(depth)[None])
                kind = 'student'
            else:
                z = encoder.teacher(rgb)
                kind = 'teacher'
        return z[0].numpy(), kind

    def query(self, frame: Frame) -> Query:
        """Encode a frame, select candidates among the stored keyframes and verify them.

        With verification on, the frame's features are extracted here (once; `commit` stores
        them) and the candidates are verified best first (`Query.verification`).
        """
        dmap = self._open_map()
        t_depth = time.perf_counter()
        depth = self.frame_depth(frame)
        t0 = time.perf_counter()
        descriptor, kind = self._describe(frame, depth)
        t1 = time.perf_counter()
        # The query is labelled with the id its insert will get when the map knows it; a fleet
        # map's ids come from the server at insert (-1 here, the id after commit).
        known = dmap.next_id() if self.config.insert_keyframes else None
        query_id = -1 if known is None else known
        candidates = self.selector.query(dmap, descriptor, frame.stamp, query_id=query_id,
                                         query_pose=frame.pose)
        fleet = cross_robot_candidates(self.fleet, descriptor, frame.stamp, query_id,
                                       self.selector.config)
        t2 = time.perf_counter()
        query = Query(stamp=frame.stamp, pose=frame.pose, frame_id=frame.frame_id,
                      descriptor=descriptor, kind=kind, candidates=list(candidates),
                      match_poses={c.match_id: c.match_pose for c in candidates},
                      timings={'encode': t1 - t0, 'search': t2 - t1,
                               **({'depth': t0 - t_depth} if self.depth_provider is not None
                                  else {})},
                      fallback=kind == 'teacher' and self.use_depth,
                      fleet_candidates=fleet)
        if self.verifier is not None:
            # the sensor's depth (frame.depth), never estimated depth: features need metres
            query.features, problem = self.verifier.features(frame)
            t3 = time.perf_counter()
            query.verification = self.verifier.check(dmap, query.candidates, query.features,
                                                     problem, frame.pose)
            query.timings['features'] = t3 - t2
            query.timings['verify'] = time.perf_counter() - t3
        return query

    def commit(self, query: Query) -> int | None:
        """Insert the keyframe (durable on return); None when insertion is switched off."""
        if not self.config.insert_keyframes:
            return None
        from dad_ros.verify.step import FEATURES

        t0 = time.perf_counter()
        # the features go into the keyframe's own transaction: both survive a crash, or neither
        attachments = dict(query.attachments)
        if query.features is not None:
            attachments[FEATURES] = query.features.to_bytes()
        query.keyframe_id = self._open_map().add(query.descriptor, query.stamp, pose=query.pose,
                                                 frame_id=query.frame_id,
                                                 attachments=attachments or None)
        self.selector.observe(query.keyframe_id, query.pose)
        if self.fleet is not None:
            self.fleet.notify()  # returns at once: the sync thread uploads it
        query.timings['insert'] = time.perf_counter() - t0
        return query.keyframe_id

    def process(self, frame: Frame) -> Query:
        """`query` then `commit`, for callers that publish nothing in between."""
        query = self.query(frame)
        self.commit(query)
        return query

    def run(self, frames: Iterable[Frame], policy: KeyframePolicy | None = None,
            ) -> Iterator[Query]:
        """Process a stream offline, keeping only the frames `policy` accepts."""
        for frame in frames:
            position = None if frame.pose is None else frame.pose.position
            if policy is None or policy.accept(frame.stamp, position):
                yield self.process(frame)

    # Map management ----------------------------------------------------------------------

    def _open_map(self) -> MapBackend:
        if self.map is None:
            msg = 'the recognizer was closed'
            raise MapError(msg)
        return self.map

    @property
    def map_size(self) -> int:
        """Keyframes in the map."""
        return len(self._open_map())

    def save_map(self) -> str:
        """Flush the map's index to disk (records are durable already); returns a summary."""
        dmap = self._open_map()
        dmap.save()
        return f'{len(dmap)} keyframes in {dmap.location}'

    def reset_map(self) -> int:
        """Delete every keyframe; returns how many were removed."""
        removed = self._open_map().reset()
        self.selector.reset()
        if self.verifier is not None:
            self.verifier.reset()
        return removed

    def close(self) -> None:
        """Stop the fleet sync, then close the map (safe to call twice)."""
        if self.fleet is not None:
            self.fleet.stop()
            self.fleet = None
        if self.map is not None:
            self.map.close()
            self.map = None
