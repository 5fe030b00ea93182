"""SALAD aggregation: optimal-transport assignment of patch features to clusters.

Follows the published model (Izquierdo & Civera, CVPR 2024) layer for layer and key for key:
`dust_bin`, `token_features.{0,2}`, `cluster_features.{0,3}`, `score.{0,3}`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dad_ros.errors import ModelConfigError
from dad_ros.model.precision import without_autocast

#: Sinkhorn iterations and entropic regularisation of the released model.
SINKHORN_ITERS = 3
SINKHORN_REG = 1.0


def log_sinkhorn_dustbin(scores: Tensor, dustbin: Tensor | float, iters: int = SINKHORN_ITERS,
                         reg: float = SINKHORN_REG) -> Tensor:
    """Log-domain Sinkhorn over clusters plus one dustbin row.

    Cluster rows carry mass 1, the dustbin row n - m and each patch column 1 (all over
    m + n); the result is scaled by m + n so every column of exp(output) sums to one.
    The marginals are built in float32 whatever the score dtype, as the reference does.

    Args:
        scores: [B, m, n] cluster-by-patch scores.
        dustbin: Scalar score of the dustbin row.
        iters: Alternating row/column updates.
        reg: Entropic regularisation (scores are divided by it).

    Returns:
        [B, m + 1, n] log transport plan, dustbin last.

    Raises:
        ModelConfigError: n <= m (the dustbin would need non-positive mass).

    """
    b, m, n = scores.shape
    if n <= m:
        msg = (f'SALAD needs more patches than clusters, got {n} patches for {m} clusters; '
               'use a larger image size')
        raise ModelConfigError(msg)
    dust = torch.as_tensor(dustbin, dtype=scores.dtype, device=scores.device)
    z = torch.cat([scores, dust.expand(b, 1, n)], dim=1) / reg
    norm = -torch.tensor(math.log(m + n), dtype=torch.float32, device=scores.device)
    log_a = norm.expand(m + 1).clone()
    log_a[-1] = log_a[-1] + math.log(n - m)
    log_b = norm.expand(n)
    log_a, log_b = log_a.expand(b, -1), log_b.expand(b, -1)
    u = torch.zeros_like(log_a, dtype=torch.promote_types(log_a.dtype, z.dtype))
    v = torch.zeros_like(log_b, dtype=u.dtype)
    for _ in range(iters):
        u = log_a - torch.logsumexp(z + v[:, None, :], dim=2)
        v = log_b - torch.logsumexp(z + u[:, :, None], dim=1)
    return z + u[:, :, None] + v[:, None, :] - norm


class Salad(nn.Module):
    """SALAD aggregator: [B, D, h, w] patch map + [B, D] CLS -> [B, g + m*l] unit descriptor."""

    def __init__(self, num_channels: int, num_clusters: int = 64, cluster_dim: int = 128,
                 token_dim: int = 256, hidden: int = 512, dropout: float = 0.3) -> None:
        super().__init__()
        self.num_clusters = num_clusters
        self.cluster_dim = cluster_dim
        self.token_dim = token_dim
        # Parameter first, then modules: the released state dict starts with dust_bin.
        self.dust_bin = nn.Parameter(torch.tensor(1.0))
        self.token_features = nn.Sequential(
            nn.Linear(num_channels, hidden), nn.ReLU(), nn.Linear(hidden, token_dim))
        drop: nn.Module = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.cluster_features = nn.Sequential(
            nn.Conv2d(num_channels, hidden, 1), drop, nn.ReLU(), nn.Conv2d(hidden, cluster_dim, 1))
        drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.score = nn.Sequential(
            nn.Conv2d(num_channels, hidden, 1), drop, nn.ReLU(),
            nn.Conv2d(hidden, num_clusters, 1))

    @property
    def descriptor_dim(self) -> int:
        """Descriptor length g + m * l."""
        return self.token_dim + self.num_clusters * self.cluster_dim

    def assignment(self, features: Tensor) -> Tensor:
        """Soft assignment of patches to clusters, dustbin dropped.

        Args:
            features: [B, D, h, w].

        Returns:
            [B, m, n]; each column sums to 1 minus that patch's dustbin share.

        """
        return self.transport(self.score(features).flatten(2))

    def transport(self, scores: Tensor) -> Tensor:
        """Sinkhorn assignment [B, m, n] from cluster scores, computed in at least float32.

        Reduced-precision scores (bf16, fp16) are widened first: the optimal-transport step
        exponentiates sums of scores, where 8 mantissa bits would move the assignment.
        """
        scores = scores.to(torch.promote_types(scores.dtype, torch.float32))
        return log_sinkhorn_dustbin(scores, self.dust_bin).exp()[:, :-1, :]

    def heads(self, features: Tensor, token: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The learned part of SALAD: its three MLPs (where the compute is).

        Args:
            features: [B, D, h, w] patch features after the ViT's final norm, in any float
                dtype: they are cast to the heads' own (a bf16 ViT feeds fp32 heads).
            token: [B, D] CLS token after the final norm.

        Returns:
            (local [B, l, n], scores [B, m, n], glob [B, g]) in the heads' dtype.

        """
        if features.shape[2] * features.shape[3] <= self.num_clusters:
            n = features.shape[2] * features.shape[3]
            msg = (f'SALAD needs more patches than clusters, got {n} patches for '
                   f'{self.num_clusters} clusters; use a larger image size')
            raise ModelConfigError(msg)
        features, token = features.to(self.dust_bin.dtype), token.to(self.dust_bin.dtype)
        local = self.cluster_features(features).flatten(2)
        scores = self.score(features).flatten(2)
        return local, scores, self.token_features(token)

    def combine(self, local: Tensor, scores: Tensor, glob: Tensor) -> Tensor:
        """Optimal transport, aggregation and the normalisations, in at least float32.

        Split from `heads` so an exported or reduced-precision network can compute the heads
        while this step (a small share of the time, but the numerically delicate one) runs
        in float32 (float64 stays float64).

        Args:
            local: [B, l, n] cluster features.
            scores: [B, m, n] cluster scores.
            glob: [B, g] global token features.

        Returns:
            [B, g + m*l] L2-normalised; the token block first, then entry (c, k) of the
            [l, m] cluster matrix at g + c*m + k (cluster index fastest).

        """
        with without_autocast(scores.device.type):  # autocast would run the bmm in bf16
            assign = self.transport(scores)  # [B, m, n]
            local, glob = local.to(assign.dtype), glob.to(assign.dtype)
            clusters = torch.bmm(local, assign.transpose(1, 2))  # [B, l, m]
            clusters = F.normalize(clusters, p=2, dim=1).flatten(1)
            desc = torch.cat([F.normalize(glob, p=2, dim=-1), clusters], dim=-1)
            return F.normalize(desc, p=2, dim=-1)

    def forward(self, features: Tensor, token: Tensor) -> Tensor:
        """Aggregate: `combine(*heads(features, token))`.

        Under autocast (bf16 training) all of SALAD runs in float32, the ViT's outputs widened:
        with the bundled demo model (126 px) the heads in bf16 moved the descriptors about 60x
        more than the whole bf16 ViT did (min cosine to fp32 over 98 forest frames 0.99948
        against 0.99999), while they are a few percent of a ViT-B's compute.

        Args:
            features: [B, D, h, w] patch features after the ViT's final norm.
            token: [B, D] CLS token after the final norm.

        Returns:
            [B, g + m*l] L2-normalised (see `combine`), float32 for reduced-precision inputs.

        """
        device = features.device.type
        if torch.is_autocast_enabled(device):
            with torch.autocast(device, enabled=False):
                return self.combine(*self.heads(features.float(), token.float()))
        return self.combine(*self.heads(features, token))
