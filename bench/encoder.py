"""Encoder speed: dad_ros teacher/student vs a plain hand-written PyTorch forward, same weights.

Prints ms per frame (median over repeats, measurements interleaved round-robin with a rotating
start so load from other processes hits every variant alike) and the ratios the project targets:
teacher / plain <= 1.05 and student / teacher <= 1.03.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from dad_ros.model import build_model
from dad_ros.model.salad import log_sinkhorn_dustbin


def plain_forward(model, x: torch.Tensor, pos: torch.Tensor, depth=None) -> torch.Tensor:
    """The same computation written directly with torch.nn.functional (the baseline)."""
    vit, agg = model.backbone, model.aggregator
    cfg = model.config
    p = vit.patch_embed.proj
    t = F.conv2d(x, p.weight, p.bias, stride=cfg.patch_size).flatten(2).transpose(1, 2)
    if depth is not None:
        d = model.depth_embed
        t = t + model.alpha * F.conv2d(depth, d.weight, d.bias, stride=cfg.patch_size
                                       ).flatten(2).transpose(1, 2)
    b, n, dim = t.shape
    t = torch.cat([vit.cls_token.expand(b, -1, -1), t], 1) + pos
    heads = cfg.num_heads
    for blk in vit.blocks:
        h = F.layer_norm(t, (dim,), blk.norm1.weight, blk.norm1.bias, 1e-6)
        qkv = F.linear(h, blk.attn.qkv.weight, blk.attn.qkv.bias)
        q, k, v = qkv.reshape(b, n + 1, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n + 1, dim)
        t = t + blk.ls1.gamma * F.linear(a, blk.attn.proj.weight, blk.attn.proj.bias)
        h = F.layer_norm(t, (dim,), blk.norm2.weight, blk.norm2.bias, 1e-6)
        h = F.gelu(F.linear(h, blk.mlp.fc1.weight, blk.mlp.fc1.bias))
        t = t + blk.ls2.gamma * F.linear(h, blk.mlp.fc2.weight, blk.mlp.fc2.bias)
    t = F.layer_norm(t, (dim,), vit.norm.weight, vit.norm.bias, 1e-6)
    cls, feats = t[:, 0], t[:, 1:]  # feats [B, n, D] as per-token rows

    def mlp(z, seq):
        w1, w2 = seq[0].weight.flatten(1), seq[3].weight.flatten(1)
        return F.linear(F.relu(F.linear(z, w1, seq[0].bias)), w2, seq[3].bias)

    local = mlp(feats, agg.cluster_features).transpose(1, 2)  # [B, l, n]
    scores = mlp(feats, agg.score).transpose(1, 2)  # [B, m, n]
    g = agg.token_features
    glob = F.linear(F.relu(F.linear(cls, g[0].weight, g[0].bias)), g[2].weight, g[2].bias)
    assign = log_sinkhorn_dustbin(scores, agg.dust_bin).exp()[:, :-1]
    v = F.normalize(torch.bmm(local, assign.transpose(1, 2)), dim=1).flatten(1)
    return F.normalize(torch.cat([F.normalize(glob, dim=-1), v], -1), dim=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--preset', default='vitb14', help='architecture (random weights)')
    parser.add_argument('--image-size', type=int, default=322, help='square input side')
    parser.add_argument('--batch-sizes', type=int, nargs='+', default=[1, 8],
                        help='batch sizes to time')
    parser.add_argument('--repeats', type=int, default=3, help='timed runs per variant')
    parser.add_argument('--threads', type=int, default=2, help='torch intra-op threads')
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = build_model(args.preset, seed=0)
    with torch.no_grad():
        model.depth_embed.bias.normal_(0, 0.1)  # make the depth path non-trivial
    s = args.image_size
    print(f'preset {args.preset}, {s}x{s}, {args.threads} threads, CPU, '
          f'descriptor {model.descriptor_dim}-d, median of {args.repeats}')
    print(f'{"batch":>5} {"plain ms/f":>11} {"teacher ms/f":>13} {"student ms/f":>13} '
          f'{"teacher/plain":>14} {"student/teacher":>16} {"max |diff|":>11}')
    with torch.inference_mode():
        pos = model.backbone.position_embedding(s, s)
        for bs in args.batch_sizes:
            gen = torch.Generator().manual_seed(bs)
            x = torch.randn(bs, 3, s, s, generator=gen)
            d = torch.rand(bs, 1, s, s, generator=gen)
            variants = {
                'plain': lambda x=x: plain_forward(model, x, pos),
                'teacher': lambda x=x: model.teacher(x),
                'student': lambda x=x, d=d: model.student(x, d),
            }
            diff = max((plain_forward(model, x, pos) - model.teacher(x)).abs().max().item(),
                       (plain_forward(model, x, pos, d) - model.student(x, d)).abs().max().item())
            times: dict[str, list[float]] = {k: [] for k in variants}
            names = list(variants)
            for r in range(args.repeats):
                for name in names[r % 3:] + names[:r % 3]:  # rotate who runs first
                    fn = variants[name]
                    start = time.perf_counter()
                    fn()
                    times[name].append((time.perf_counter() - start) * 1000 / bs)
            med = {k: statistics.median(v) for k, v in times.items()}
            print(f'{bs:>5} {med["plain"]:>11.1f} {med["teacher"]:>13.1f} '
                  f'{med["student"]:>13.1f} {med["teacher"] / med["plain"]:>14.3f} '
                  f'{med["student"] / med["teacher"]:>16.3f} {diff:>11.2e}')


if __name__ == '__main__':
    main()
