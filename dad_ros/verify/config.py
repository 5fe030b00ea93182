"""Every threshold of geometric verification, in one place, with the reason for its default.

The defaults were chosen on generated RGB-D pairs (`dad_ros.sim.pairs`, the tuning seeds),
never on the held-out seeds; `bench/verify.py --tune` re-runs that choice and docs/verify.md
records the sweep. Values in pixels are for the image the features came from.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from dad_ros.errors import ConfigError
from dad_ros.util.jsontypes import JsonObject

if TYPE_CHECKING:
    import numpy as np

#: Pose of the optical frame in the base frame by default, (x, y, z, qx, qy, qz, qw): the REP 103
#: rotation (optical z = base x, optical x = -base y, optical y = -base z, `util.se3`'s
#: OPTICAL_IN_BODY) with no offset, i.e. "the base frame is the camera's body frame".
DEFAULT_CAMERA_TO_BASE = (0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5)

#: What happens to candidates that cannot be verified (`StepConfig.unverifiable`).
UNVERIFIABLE = ('reject', 'pass')
PNP_METHODS = ('magsac', 'sqpnp')


@dataclass(frozen=True)
class VerifyConfig:
    """Settings of feature extraction, matching, pose estimation, acceptance and covariance.

    Attributes:
        max_features: SIFT keypoints per frame (strongest first).
        contrast_threshold: SIFT's detection threshold; low, because forest frames under fog
            have little contrast and CLAHE has already equalised them.
        sift_octave_layers: SIFT scale levels per octave (Lowe: 3). More levels sample scale
            more finely (more keypoints survive blur and a change of distance); OpenCV divides
            `contrast_threshold` by this number, so more levels also detect weaker features.
        sift_precise_upscale: OpenCV's precise 2x upscaling of the first octave (no half-pixel
            localisation bias); off, as OpenCV's default.
        clahe_clip: CLAHE clip limit applied to the grey image before SIFT (0: off). Fog,
            gamma and exposure changes between visits otherwise cost half the matches.
        clahe_grid: CLAHE tiles per image side.
        min_depth_m: nearer depth is treated as invalid (sensor minimum range).
        max_depth_m: farther depth is not used: features are detected, and lifted, only where
            depth lies within [min_depth_m, max_depth_m]. Depth noise grows with range squared.
        mask_dilate_px: the valid-depth detection mask is dilated by this many pixels, so
            keypoints on the rim of a trunk are kept.
        detect_without_depth: detect SIFT in the whole image, not only where depth is valid;
            keypoints without depth keep a NaN point and serve as the 2-D side of PnP (the
            query's pixels need no depth, and `both_directions` lifts the other side). For
            sparse depth (stereo on untextured areas, short-range time of flight).
        depth_edge_ratio: a keypoint is lifted only if the valid depths of its 3x3 window
            agree within this fraction of their median (no 3-D point on a silhouette).
        ratio: Lowe's ratio test (best distance < ratio x second best).
        mutual: also require the match to be the query feature's nearest neighbour.
        root_sift: compare descriptors as RootSIFT (Arandjelovic and Zisserman 2012: L1
            normalised, square-rooted, so Euclidean distance is the Hellinger kernel), at
            matching time; stored descriptors stay plain SIFT. Measured on the hard tuning
            pairs (docs/verify.md).
        pnp_method: 'magsac' (OpenCV USAC MAGSAC++, P3P samples) or 'sqpnp' (classic RANSAC
            with SQPnP); the same poses on the tuning pairs, MAGSAC 6x faster on rejections.
        reproj_px: PnP RANSAC inlier threshold, pixels.
        ransac_iterations: PnP RANSAC iterations (upper bound; it stops at `confidence`).
        confidence: RANSAC confidence.
        agree_dist_m: 3-D agreement: an inlier whose query point also has depth agrees when
            its two 3-D points lie within agree_dist_m + agree_dist_rel * depth.
        agree_dist_rel: range-proportional part of that distance (depth noise grows).
        min_agree_fraction: at least this fraction of the inliers that have query depth must
            agree (checked when at least min_agree_checked of them have query depth).
        min_agree_checked: fewer inliers with query depth than this skip the agreement test.
        min_inliers: accept only with at least this many inliers.
        min_spread: inlier spread: the smaller standard deviation of the inlier pixels,
            normalised by the image size (a uniform spread is 0.29), measured after leaving out
            the `spread_trim` inliers that widen it most; rejects clustered inliers.
        spread_trim: inliers left out of the spread measurement: a pose whose inliers lie on
            one trunk (a line in the image, rotation about it unconstrained) must not pass on
            the strength of one or two coincidental inliers elsewhere.
        max_translation_m: sanity bound on the loop's translation.
        kabsch_fallback: when PnP finds no acceptable pose, try 3-point 3-D/3-D RANSAC (Kabsch)
            on the matches with depth on both sides.
        kabsch_dist_m: Kabsch RANSAC inlier distance (plus agree_dist_rel * depth).
        pixel_sigma: keypoint position noise, pixels, of the covariance's noise model.
        depth_sigma_rel2: depth noise of the sensor, sigma_z = depth_sigma_rel2 * Z^2 (metres;
            stereo depth cameras grow with range squared). The PnP refinement weights each
            point by it and the covariance propagates it.
        cov_inflation: factor on the PnP noise-model covariance, calibrated on the tuning
            seeds so that the 92nd percentile of the NEES of accepted true pairs is
            chi-square(6)'s (`sim.calibration.calibrate_tail`; the median then sits below
            chi-square's, see docs/verify.md).
        kabsch_cov_inflation: the same factor for poses from the Kabsch fallback (their
            covariance comes from 3-D residuals).
        cov_floor_t_m: standard deviation added to each translation axis (metres): errors no
            noise model explains (calibration, rendering) that many inliers do not average away.
        cov_floor_r_rad: the same for each rotation axis (radians).
        guided: after a first pose (PnP or Kabsch), match again within `guided_window_px` of
            where each match point projects and estimate again (`dad_ros.verify.guided`);
            RTAB-Map's `Reg/RepeatOnce`.
        guided_window_px: radius of that search window, pixels (RTAB-Map's
            `Vis/CorGuessWinSize` default, 40 px).
        guided_ratio: Lowe's ratio among the query keypoints inside the window.
        guided_min_inliers: a first pose with fewer inliers is too likely a random one to
            guide anything; it is not re-matched.
        guided_min_spread: nor is a first pose whose inliers are clustered (spread below
            this): inliers on one trunk leave the rotation about it free, and re-matching
            along such a wrong guess grew 13 inliers to 33 for a pose 2.7 m / 25 deg off
            (tuning pair f11-true-008).
        both_directions: when query -> match finds no acceptable pose, verify match -> query
            (the query's depth, the match's pixels) and invert the result.
        two_sided: when every PnP and Kabsch estimate is rejected, P3P RANSAC over both
            sides' 3-D matches at once (match depth into the query, query depth into the
            match), on the plain matches and after re-matching in both images around each
            first pose that passes the `guided_*` gates. Off until measured (docs/verify.md).
        two_sided_min_inliers: the inlier count the two-sided and essential estimates need
            (their scale rests on few depths; every wrong or outside pose of theirs on the
            hard pairs had 15-19 inliers).
        two_sided_hypotheses: P3P samples of that re-estimate's RANSAC (from scratch, so a
            wrong guiding pose does not carry over).
        essential: when every other estimate is rejected, a pose from all ratio-test matches
            (essential matrix, `dad_ros.verify.essential`), scaled by the matches with depth
            on either side, guides re-matching in both images; the pose is then estimated
            from scratch over both sides' 3-D matches. For sparse depth; off until measured
            (docs/verify.md).
        essential_iterations: its RANSAC iterations (upper bound): few of the matches of a
            hard pair are right, and a 5-point sample needs all five right.
        essential_px: the essential matrix RANSAC's inlier threshold (Sampson), pixels.
        essential_min_depths: matches with depth (on either side, rays meeting at
            `essential_parallax_deg` or more) needed to fix the metric scale.
        essential_parallax_deg: a match whose rays meet at a smaller angle does not vote on
            the scale (it triangulates to any depth).

    """

    max_features: int = 2000
    contrast_threshold: float = 0.01
    sift_octave_layers: int = 3
    sift_precise_upscale: bool = False
    clahe_clip: float = 3.0
    clahe_grid: int = 8
    min_depth_m: float = 0.2
    max_depth_m: float = 20.0
    mask_dilate_px: int = 2
    detect_without_depth: bool = False
    depth_edge_ratio: float = 0.05
    ratio: float = 0.85
    mutual: bool = True
    root_sift: bool = False
    pnp_method: str = 'magsac'
    reproj_px: float = 3.0
    ransac_iterations: int = 1000
    confidence: float = 0.999
    agree_dist_m: float = 0.1
    agree_dist_rel: float = 0.02
    min_agree_fraction: float = 0.8
    min_agree_checked: int = 6
    min_inliers: int = 15
    min_spread: float = 0.03
    spread_trim: int = 2
    max_translation_m: float = 10.0
    kabsch_fallback: bool = True
    kabsch_dist_m: float = 0.1
    pixel_sigma: float = 0.5
    depth_sigma_rel2: float = 0.001
    cov_inflation: float = 1.13
    kabsch_cov_inflation: float = 1.79
    cov_floor_t_m: float = 0.002
    cov_floor_r_rad: float = 1e-4
    guided: bool = True
    guided_window_px: float = 40.0
    guided_ratio: float = 0.9
    guided_min_inliers: int = 8
    guided_min_spread: float = 0.03
    both_directions: bool = True
    two_sided: bool = False
    two_sided_hypotheses: int = 200
    two_sided_min_inliers: int = 20
    essential: bool = False
    essential_iterations: int = 10000
    essential_px: float = 1.5
    essential_min_depths: int = 4
    essential_parallax_deg: float = 0.5

    def __post_init__(self) -> None:
        checks = [
            (self.max_features >= 8, 'max_features must be at least 8'),
            (self.contrast_threshold > 0, 'contrast_threshold must be positive'),
            (1 <= self.sift_octave_layers <= 10, 'sift_octave_layers must be within 1..10'),
            (self.clahe_clip >= 0, 'clahe_clip must be >= 0 (0 = off)'),
            (self.clahe_grid >= 1, 'clahe_grid must be >= 1'),
            (0 <= self.min_depth_m < self.max_depth_m, 'need 0 <= min_depth_m < max_depth_m'),
            (self.mask_dilate_px >= 0, 'mask_dilate_px must be >= 0'),
            (self.depth_edge_ratio > 0, 'depth_edge_ratio must be positive'),
            (0 < self.ratio <= 1, 'ratio must be within (0, 1]'),
            (self.pnp_method in PNP_METHODS, f'pnp_method must be one of {PNP_METHODS}'),
            (self.reproj_px > 0, 'reproj_px must be positive'),
            (self.ransac_iterations >= 10, 'ransac_iterations must be at least 10'),
            (0 < self.confidence < 1, 'confidence must be within (0, 1)'),
            (self.agree_dist_m > 0 and self.agree_dist_rel >= 0,
             'agree_dist_m must be positive and agree_dist_rel >= 0'),
            (0 <= self.min_agree_fraction <= 1, 'min_agree_fraction must be within [0, 1]'),
            (self.min_inliers >= 4, 'min_inliers must be at least 4 (a pose needs 4 points)'),
            (self.min_spread >= 0, 'min_spread must be >= 0'),
            (self.spread_trim >= 0, 'spread_trim must be >= 0'),
            (self.max_translation_m > 0, 'max_translation_m must be positive'),
            (self.kabsch_dist_m > 0, 'kabsch_dist_m must be positive'),
            (self.pixel_sigma > 0, 'pixel_sigma must be positive'),
            (self.depth_sigma_rel2 >= 0, 'depth_sigma_rel2 must be >= 0'),
            (self.min_agree_checked >= 1, 'min_agree_checked must be at least 1'),
            (self.cov_inflation > 0 and self.kabsch_cov_inflation > 0,
             'cov_inflation and kabsch_cov_inflation must be positive'),
            (self.guided_window_px > 0, 'guided_window_px must be positive'),
            (0 < self.guided_ratio <= 1, 'guided_ratio must be within (0, 1]'),
            (self.guided_min_inliers >= 4, 'guided_min_inliers must be at least 4'),
            (self.guided_min_spread >= 0, 'guided_min_spread must be >= 0'),
            (self.essential_px > 0, 'essential_px must be positive'),
            (self.two_sided_hypotheses >= 1, 'two_sided_hypotheses must be at least 1'),
            (self.two_sided_min_inliers >= 4, 'two_sided_min_inliers must be at least 4'),
            (self.essential_iterations >= 10, 'essential_iterations must be at least 10'),
            (self.essential_min_depths >= 1, 'essential_min_depths must be at least 1'),
            (self.essential_parallax_deg >= 0, 'essential_parallax_deg must be >= 0'),
            (self.cov_floor_t_m > 0 and self.cov_floor_r_rad > 0,
             'cov_floor_t_m and cov_floor_r_rad must be positive (never a singular covariance)'),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f'verify settings: {message}')

    # Any: values for fields of several types, checked by the dataclass' __post_init__
    def replace(self, **changes: Any) -> VerifyConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    # Any: YAML, JSON or ROS parameter values for fields of several types, checked by
    # __post_init__ (a wrong type raises TypeError, which callers turn into ConfigError)
    def from_mapping(cls, values: Mapping[str, Any]) -> VerifyConfig:
        """From a dict of field names (YAML, JSON, ROS parameters); unknown keys are errors."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(f'unknown verify settings: {", ".join(unknown)} '
                              f'(known: {", ".join(sorted(names))})')
        return cls(**dict(values))

    def as_dict(self) -> JsonObject:
        """Field names and values."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class StepConfig:
    """Settings of the verification step (the node's `verify_*` parameters).

    Attributes:
        max_loops: candidates are verified best first until this many are accepted.
        unverifiable: 'reject' or 'pass' (see the module docstring).
        consistency_frames: consecutive keyframes that must agree before an edge is
            published (1: off).
        consistency_m: largest translation between an edge and the one predicted from the
            previous keyframe's edge and odometry.
        consistency_deg: the same for rotation.
        consistency_tolerance_s: the two edges' match keyframes lie within this map time.
        camera_to_base: pose of the optical frame in the base frame, (x, y, z, qx, qy, qz, qw).
        verify: the thresholds of `dad_ros.verify.verify`.

    """

    max_loops: int = 1
    unverifiable: str = 'reject'
    consistency_frames: int = 1
    consistency_m: float = 0.5
    consistency_deg: float = 5.0
    consistency_tolerance_s: float = 5.0
    camera_to_base: tuple[float, ...] = DEFAULT_CAMERA_TO_BASE
    verify: VerifyConfig = field(default_factory=VerifyConfig)

    def __post_init__(self) -> None:
        if self.unverifiable not in UNVERIFIABLE:
            raise ValueError(f'unverifiable must be one of {UNVERIFIABLE}, '
                             f'got {self.unverifiable!r}')
        if self.max_loops < 1 or self.consistency_frames < 1:
            raise ValueError('max_loops and consistency_frames must be at least 1')
        if len(self.camera_to_base) != 7:
            raise ValueError(f'camera_to_base needs 7 values, got {len(self.camera_to_base)}')

    @property
    def camera_to_base_matrix(self) -> np.ndarray:
        """4x4 pose of the optical frame in the base frame."""
        from dad_ros.util.se3 import make_transform  # numpy: loaded on use, not with settings

        return make_transform(self.camera_to_base[:3], self.camera_to_base[3:])
