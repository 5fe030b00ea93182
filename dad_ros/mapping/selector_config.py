"""Candidate-selection settings, apart from the selector so settings code stays numpy-free.

The node's parameter table (`dad_ros.pipeline.node_config`) and the loop evaluation take their
defaults from here; `dad_ros.mapping.loop_closure` re-exports both names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dad_ros.errors import ConfigError

SCOPES = ('session', 'all')


@dataclass(frozen=True)
class SelectorConfig:
    """Candidate selection settings.

    Attributes:
        min_score: minimum cosine similarity of a match.
        top_k: most candidates per query.
        exclude_recent_s: ignore matches closer in time than this to the query (seconds).
        exclude_recent_m: ignore matches the robot passed within this travelled distance
            (metres along its path, needs poses; 0 disables).
        exclude_scope: 'session' applies the recency rules within the current session only
            (other sessions are always eligible: bags replayed with old stamps still match);
            'all' applies the time window to every session.
        duplicate_window_s: a match within this time of a better match of the same session
            is a duplicate of it (0 disables).
        duplicate_radius_m: a match whose pose lies within this distance of a better match's
            is a duplicate (0 disables; needs poses).
        match_consistency_frames: consecutive queries that must agree on a match before it
            is accepted (1: off).
        consistency_tolerance_s: how far apart (map time, same session) the matches of
            consecutive queries may be and still agree.
        search_k: matches fetched from the map per query before filtering (0: 8 x top_k + 8).

    """

    # The defaults are born here; the node's parameters of the same name reference them.
    min_score: float = 0.6
    top_k: int = 5
    exclude_recent_s: float = 30.0
    exclude_recent_m: float = 0.0
    exclude_scope: str = 'session'
    duplicate_window_s: float = 2.0
    duplicate_radius_m: float = 0.0
    match_consistency_frames: int = 1
    consistency_tolerance_s: float = 5.0
    search_k: int = 0

    def __post_init__(self) -> None:
        problems = []
        if not -1.0 <= self.min_score <= 1.0:
            problems.append(f'min_score must be in [-1, 1], not {self.min_score}')
        if self.top_k < 1:
            problems.append(f'top_k must be at least 1, not {self.top_k}')
        if self.match_consistency_frames < 1:
            problems.append('match_consistency_frames must be at least 1, not '
                            f'{self.match_consistency_frames}')
        if self.search_k < 0:
            problems.append(f'search_k must be 0 (auto) or positive, not {self.search_k}')
        for name in ('exclude_recent_s', 'exclude_recent_m', 'duplicate_window_s',
                     'duplicate_radius_m', 'consistency_tolerance_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                problems.append(f'{name} must be a finite number >= 0, not {value}')
        if self.exclude_scope not in SCOPES:
            problems.append(f'exclude_scope must be one of {SCOPES}, not '
                            f'{self.exclude_scope!r}')
        if problems:
            raise ConfigError('; '.join(problems))

    @property
    def fetch_k(self) -> int:
        """How many raw matches to ask the map for."""
        return self.search_k or 8 * self.top_k + 8
