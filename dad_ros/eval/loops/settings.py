"""The settings of the loop-closure scoring and of the pose graph, importable without numpy.

`dad_ros posegraph --help` shows these defaults, so they live apart from the code that uses
them (`dad_ros.eval.loops.scoring`, `dad_ros.eval.loops.posegraph`, which re-export every name
here). Each default is written once: the recency window is the candidate selector's
(`SelectorConfig.exclude_recent_s`, which the node's parameter references), the radius
WildCross' and the pose bar issue 10's (`dad_ros.defaults`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from dad_ros import defaults
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.mapping.selector_config import SelectorConfig

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

#: Default stamp tolerance (s) when an edge's stamp is looked up among the nodes; keyframe stamps
#: are RGB header stamps, so they match a ground-truth frame exactly.
STAMP_TOLERANCE = 0.05
#: What verified edges can be ranked by in the precision-recall curve.
EDGE_RANKINGS = ('inliers', 'score')
#: Robust kernels for loop factors ('none': plain Gaussian).
KERNELS = ('cauchy', 'huber', 'none')
#: Default kernel width (whitened residual norm of the 6-D factor).
DEFAULT_KERNEL_K = 3.0


@dataclass(frozen=True)
class ScoringConfig:
    """What counts as a correct loop and as a revisit.

    Attributes:
        radius_m: places within this distance are the same place (candidates, revisits).
        exclude_recent_s: the node's recency window; revisits count only matches outside it.
        max_translation_m: a verified edge's largest translation error against ground truth.
        max_rotation_deg: a verified edge's largest rotation error against ground truth.
        tolerance_s: how far a loop's stamp may lie from its ground-truth node.

    """

    radius_m: float = defaults.WILDCROSS_RADIUS_M
    exclude_recent_s: float = SelectorConfig.exclude_recent_s
    max_translation_m: float = defaults.LOOP_MAX_TRANSLATION_M
    max_rotation_deg: float = defaults.LOOP_MAX_ROTATION_DEG
    tolerance_s: float = STAMP_TOLERANCE

    def __post_init__(self) -> None:
        for name in ('radius_m', 'max_translation_m', 'max_rotation_deg', 'tolerance_s'):
            if not getattr(self, name) > 0:
                raise LoopDataError(f'{name} must be positive, got {getattr(self, name)}')
        if not self.exclude_recent_s >= 0:
            raise LoopDataError(f'exclude_recent_s must be >= 0, got {self.exclude_recent_s}')


@dataclass(frozen=True)
class DriftModel:
    """How simulated odometry drifts: noise on each ground-truth increment.

    Each increment `T_i = inv(P_i) P_(i+1)` becomes `T_i Exp(delta)`, `delta` drawn from a
    zero-mean Gaussian (right perturbation, translation first) with standard deviations
    proportional to the step: translation `translation_frac * step` per axis (wheel or visual
    odometry errs by a few percent of distance), heading `heading_deg_per_sqrt_m * sqrt(step)`
    and roll/pitch `tilt_deg_per_sqrt_m * sqrt(step)` (random walks in angle). The same
    covariance is the odometry factor's noise model, so the graph's weights are honest.

    Attributes:
        translation_frac: translation sigma per axis as a fraction of the step length.
        heading_deg_per_sqrt_m: yaw random walk, degrees per square-root metre.
        tilt_deg_per_sqrt_m: roll and pitch random walk, degrees per square-root metre.
        min_sigma_m: translation sigma floor (a standing robot still gets a usable factor).
        min_sigma_deg: rotation sigma floor.

    """

    translation_frac: float = 0.03
    heading_deg_per_sqrt_m: float = 0.3
    tilt_deg_per_sqrt_m: float = 0.03
    min_sigma_m: float = 0.002
    min_sigma_deg: float = 0.01

    def __post_init__(self) -> None:
        for name in ('translation_frac', 'heading_deg_per_sqrt_m', 'tilt_deg_per_sqrt_m'):
            if not getattr(self, name) >= 0:
                raise LoopDataError(f'{name} must be >= 0, got {getattr(self, name)}')
        for name in ('min_sigma_m', 'min_sigma_deg'):
            if not getattr(self, name) > 0:
                raise LoopDataError(f'{name} must be positive, got {getattr(self, name)}')

    def covariance(self, step_m: float) -> NDArray[np.float64]:
        """6x6 (translation first) noise of one increment of length `step_m`."""
        import numpy as np

        s_t = max(self.translation_frac * step_m, self.min_sigma_m)
        root = math.sqrt(max(step_m, 0.0))
        floor = math.radians(self.min_sigma_deg)
        s_tilt = max(math.radians(self.tilt_deg_per_sqrt_m) * root, floor)
        s_yaw = max(math.radians(self.heading_deg_per_sqrt_m) * root, floor)
        return np.diag([s_t ** 2] * 3 + [s_tilt ** 2, s_tilt ** 2, s_yaw ** 2])


def check_nominal_sigmas(sigma_m: float, sigma_deg: float) -> None:
    """Refuse the sigmas of an unverified candidate's covariance unless both are positive."""
    if not (sigma_m > 0 and sigma_deg > 0):
        raise LoopDataError(f'nominal sigmas must be positive, got {sigma_m} m, {sigma_deg} deg')


@dataclass(frozen=True)
class GraphSettings:
    """Everything the three-way comparison decides.

    Attributes:
        drift: the simulated odometry's noise.
        seed: odometry noise seed.
        kernel: robust kernel of loop factors ('cauchy', 'huber', 'none').
        kernel_k: its width (whitened residual norm).
        nominal_sigma_m, nominal_sigma_deg: the covariance given to unverified candidates
            (with an identity transform).
        candidate_max_rank: candidates of this rank or better become loops.
        max_iterations: Levenberg-Marquardt iteration cap.
        tolerance_s: stamp tolerance when loop ends are looked up among the nodes.

    """

    drift: DriftModel = field(default_factory=DriftModel)
    seed: int = 0
    kernel: str = 'cauchy'
    kernel_k: float = DEFAULT_KERNEL_K
    nominal_sigma_m: float = 2.0
    nominal_sigma_deg: float = 10.0
    candidate_max_rank: int = 1
    max_iterations: int = 100
    tolerance_s: float = STAMP_TOLERANCE

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise LoopDataError(f'kernel must be one of {", ".join(KERNELS)}, not '
                                f'{self.kernel!r}')
        if not self.kernel_k > 0:
            raise LoopDataError(f'kernel_k must be positive, got {self.kernel_k}')
        if self.candidate_max_rank < 1:
            raise LoopDataError(f'candidate_max_rank must be >= 1, got '
                                f'{self.candidate_max_rank}')
        check_nominal_sigmas(self.nominal_sigma_m, self.nominal_sigma_deg)
