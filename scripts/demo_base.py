"""The recipe of the demo's bundled base model, `models/dad_ros_demo_salad.ckpt`.

SALAD is a DINOv2 ViT pretrained on 142 M images and fine-tuned for place recognition; the
demo's stand-in is a 2-block, width-128 ViT that has seen nothing but synthetic forests, so the
recipe has to give it the two things DINOv2 brings to SALAD: patch features that survive
changes of light, season and fog, and features that know where in the image they are (SALAD
aggregates patches without their position, so only the patch features can carry the layout of
a place). Two stages, both on the RGB of eight synthetic forests that the demo never evaluates
(seeds 101-108, ten traversals each, at the demo's 160x120 rendering without `detail`):

1. Dense pretraining of the ViT (`pretrain`): from photometrically augmented RGB it predicts
   the scene's depth map (a linear 14x14-pixel head per patch token, smooth-L1) and each
   patch's own position in the image (a linear head, MSE). Depth is the same under every
   lighting, so the features learn to ignore it; the position target puts the layout into
   every token. 1500 steps of 64 frames, AdamW 1e-3, cosine, bf16 autocast.
2. Place training of the whole model (`train_places`): batches of 16 places x 4 views (5 m /
   10 deg positives from other traversals, `dad_ros.train.pairs`), photometric and small
   geometric augmentation, a supervised contrastive loss (temperature 0.05; frames more than
   50 m away are the negatives, 5-50 m ones are ignored), AdamW 3e-3 for the SALAD head and
   1e-4 for the ViT, 900 steps, cosine, bf16 autocast (SALAD itself runs fp32).

Both stages are deterministic on one CPU thread (every random draw comes from the recipe's
seed). `--dense-target texture|none` (issue 21) builds another base whose stage 1 never reads
depth; `--fp32` drops the bf16 autocast, which on a CPU without bf16 units (AVX2 only) makes a
step about 12 times slower. `scripts/demo.py --make-base DIR` runs `make_base` and compares the
result's fingerprint with the bundled file; measured figures are in docs/demo.md.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from dad_ros.frames.cache import FrameStore
    from dad_ros.model import DadModel

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class BaseRecipe:
    """Every choice of the bundled base model (changing one changes its fingerprint)."""

    seeds: tuple[int, ...] = tuple(range(101, 109))
    traversals: int = 10
    frames: int = 390
    size: str = '160x120'
    fps: float = 1.0
    speed: float = 2.0
    path_length: float = 600.0
    image_size: int = 126
    max_depth: float = 60.0
    # the tiny preset's ViT with a 8 x 16 + 32 = 160-d SALAD head
    embed_dim: int = 128
    depth: int = 2
    num_clusters: int = 8
    cluster_dim: int = 16
    token_dim: int = 32
    hidden: int = 64
    seed: int = 0
    threads: int = 1
    bf16: bool = True  # autocast in both stages; about 12x slower than fp32 on an AVX2-only CPU
    # stage 1: a dense target + patch-position pretraining
    dense_target: str = 'depth'  # 'depth' (the bundled base), 'texture' (RGB only) or 'none'
    pretrain_steps: int = 1500
    pretrain_batch: int = 64
    pretrain_lr: float = 1e-3
    pretrain_warmup: int = 50
    sensor_range_m: float = 40.0  # synth's --max-range: no return beyond it
    position_weight: float = 1.0
    # stage 2: places, supervised contrastive loss
    steps: int = 900
    places_per_batch: int = 16
    views: int = 4
    head_lr: float = 3e-3
    backbone_lr: float = 1e-4
    warmup: int = 30
    weight_decay: float = 1e-4
    temperature: float = 0.05
    positive_radius: float = 5.0
    positive_heading_deg: float = 10.0
    negative_radius: float = 50.0
    exclude_adjacent_s: float = 10.0
    anchor_every: int = 2
    min_positives: int = 4
    augment: float = 0.5

    def forest_name(self, seed: int) -> str:
        """Folder and traversal-name prefix of one training forest."""
        return f'B{seed}'

    def synth_args(self, seed: int, out: Path) -> list[str]:
        """`dad_ros synth` arguments that render training forest `seed` into `out`."""
        return ['synth', '--out', str(out), '--seed', str(seed), '--traversals',
                str(self.traversals), '--frames', str(self.frames), '--size', self.size,
                '--fps', str(self.fps), '--speed', str(self.speed), '--path-length',
                str(self.path_length), '--prefix', self.forest_name(seed)]


RECIPE = BaseRecipe()


# --------------------------------------------------------------------------- data


def render(recipe: BaseRecipe, data: Path) -> list[Path]:
    """Render the training forests (a forest already rendered with these settings is kept)."""
    bags = []
    for seed in recipe.seeds:
        out = data / recipe.forest_name(seed)
        if not (out / 'synth.json').exists():
            cmd = [sys.executable, '-m', 'dad_ros.cli', *recipe.synth_args(seed, out)]
            print(f'$ dad_ros {" ".join(cmd[3:])}', flush=True)
            subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        else:
            _check_manifest(recipe, seed, out)
        bags += [out / f'{recipe.forest_name(seed)}-{i:02d}'
                 for i in range(1, recipe.traversals + 1)]
    return bags


def _check_manifest(recipe: BaseRecipe, seed: int, out: Path) -> None:
    """Refuse a forest folder rendered with other settings than the recipe's."""
    from dad_ros.errors import ConfigError

    info = json.loads((out / 'synth.json').read_text())
    want = {'seed': seed, 'frames': recipe.frames, 'size': [int(v) for v in
            recipe.size.split('x')], 'path_length': recipe.path_length,
            'fps': recipe.fps, 'speed': recipe.speed}
    got = {k: info.get(k) for k in want}
    if got != want or info.get('detail', 0.0) != 0.0 or len(info['traversals']) < \
            recipe.traversals:
        raise ConfigError(f'{out} holds another rendering ({got}); remove it to re-render')


def load_store(recipe: BaseRecipe, bags: Sequence[Path], cache: Path,
               need_depth: bool) -> FrameStore:
    """Preprocess the training traversals (cached) into one frame store."""
    from dad_ros.frames.cache import FrameStore, load_traversal
    from dad_ros.model import Preprocessor

    pre = Preprocessor(image_size=recipe.image_size, resize='tensor',
                       max_depth=recipe.max_depth, depth_norm='metric')
    topics: dict[str, str | None] = {'rgb': None, 'depth': None, 'pose': None}
    return FrameStore([load_traversal(str(b), cache, pre, topics, 1, need_depth)
                       for b in bags])


# --------------------------------------------------------------------------- stage 1

#: Stage 1's dense per-patch target: what the ViT is asked to predict besides its position.
DENSE_TARGETS = ('depth', 'texture', 'none')


def _cosine(steps: int, warmup: int, linear_from_zero: bool) -> Callable[[int], float]:
    """Learning-rate factor: linear warm-up, then a cosine to zero over the run."""

    def factor(step: int) -> float:
        if linear_from_zero:  # stage 1: the warm-up ramp multiplies the whole cosine
            return min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * step / steps))
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, steps - warmup)))

    return factor


def texture_target(rgb: torch.Tensor, patch: int) -> torch.Tensor:
    """Each patch's luminance, normalised to zero mean and unit spread within the patch.

    An RGB-only dense target: the un-augmented frame's local texture without its brightness
    or contrast, so the augmented view's features must keep the texture and drop the light.
    `rgb` is ImageNet-normalised [B, 3, H, W]; returns [B, 1, H, W].
    """
    import torch.nn.functional as F

    from dad_ros.model.preprocess import IMAGENET_MEAN, IMAGENET_STD

    mean = rgb.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = rgb.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    lum = (rgb * std + mean).mean(dim=1, keepdim=True)
    b, _, h, w = lum.shape
    tiles = F.unfold(lum, patch, stride=patch)  # [B, patch*patch, tokens]
    tiles = (tiles - tiles.mean(1, keepdim=True)) / (tiles.std(1, keepdim=True) + 0.05)
    return F.fold(tiles, (h, w), patch, stride=patch)


def dense_loss(recipe: BaseRecipe, pred: torch.Tensor, rgb: torch.Tensor,
               depth: torch.Tensor | None, patch: int) -> torch.Tensor:
    """Stage 1's dense term: smooth-L1 on near-is-1 depth, or MSE on the patch texture."""
    import torch
    import torch.nn.functional as F

    if recipe.dense_target == 'depth':
        assert depth is not None
        far = recipe.sensor_range_m / recipe.max_depth  # normalised depth of the sensor range
        target = torch.where(depth > 0, 1.0 - depth / far, torch.zeros_like(depth))
        return F.smooth_l1_loss(pred, target, beta=0.05)
    return F.mse_loss(pred, texture_target(rgb, patch))


def pretrain(model: DadModel, store: FrameStore, recipe: BaseRecipe,
             log: Callable[[dict[str, Any]], None]) -> None:
    """Stage 1: the ViT learns a dense target and patch position from augmented RGB.

    The heads are dropped afterwards. `dense_target` 'texture' and 'none' never read depth.
    """
    import numpy as np
    import torch
    import torch.nn.functional as F
    from torch import nn
    from tqdm import tqdm

    from dad_ros.errors import ConfigError
    from dad_ros.train.augment import augment

    if recipe.dense_target not in DENSE_TARGETS:
        raise ConfigError(f'dense_target {recipe.dense_target!r}: use one of {DENSE_TARGETS}')
    patch = model.backbone.patch_size
    dense = recipe.dense_target != 'none'
    heads = [nn.Linear(recipe.embed_dim, patch * patch)] if dense else []  # a tile per token
    position_head = nn.Linear(recipe.embed_dim, 2)
    params = [*model.backbone.parameters(), *(p for hd in heads for p in hd.parameters()),
              *position_head.parameters()]
    opt = torch.optim.AdamW(params, lr=recipe.pretrain_lr, weight_decay=recipe.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, _cosine(recipe.pretrain_steps, recipe.pretrain_warmup, True))
    rng = np.random.default_rng(recipe.seed)
    gen = torch.Generator().manual_seed(recipe.seed)
    model.train()
    losses = []
    for step in tqdm(range(1, recipe.pretrain_steps + 1), desc='pretrain', unit='step'):
        idx = np.sort(rng.choice(len(store), recipe.pretrain_batch, replace=False))
        rgb, depth = store.gather(idx)
        clean = torch.from_numpy(rgb)
        x = augment(clean, gen, recipe.augment, geometric=False)  # no zoom
        d = None if depth is None else torch.from_numpy(depth)
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=recipe.bf16):
            feats, _ = model.backbone(x)  # [B, D, h, w]
            b, _, h, w = feats.shape
            if dense:
                tiles = heads[0](feats.permute(0, 2, 3, 1)).reshape(b, h, w, patch, patch)
                pred = tiles.permute(0, 1, 3, 2, 4).reshape(b, 1, h * patch, w * patch)
        loss = dense_loss(recipe, pred.float(), clean, d, patch) if dense else \
            torch.zeros(())
        ys, xs = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing='ij')
        where = torch.stack([xs, ys], -1).expand(b, h, w, 2)
        position_loss = F.mse_loss(position_head(feats.float().permute(0, 2, 3, 1)), where)
        loss = loss + recipe.position_weight * position_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if step % 50 == 0:
            log({'stage': 'pretrain', 'step': step, 'loss': float(np.mean(losses[-50:])),
                 'position_loss': position_loss.item()})


# --------------------------------------------------------------------------- stage 2


def supcon_loss(z: torch.Tensor, labels: torch.Tensor, positions: torch.Tensor,
                temperature: float, negative_radius: float) -> torch.Tensor:
    """Supervised contrastive loss over a places x views batch.

    Each view is pulled to the other views of its place against every frame more than
    `negative_radius` metres away; frames nearer than that but of another place are left out
    of the softmax (they may show the same trees).
    """
    import torch
    import torch.nn.functional as F

    z = F.normalize(z, dim=1)
    logits = z @ z.T / temperature
    same = (labels[:, None] == labels[None]) & ~torch.eye(len(z), dtype=torch.bool)
    far = torch.cdist(positions.double(), positions.double()) > negative_radius
    logits = logits.masked_fill(~(same | far), -1e9)
    logp = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    return -(logp * same).sum(1).div(same.sum(1).clamp_min(1)).mean()


def train_places(model: DadModel, store: FrameStore, recipe: BaseRecipe,
                 log: Callable[[dict[str, Any]], None]) -> None:
    """Stage 2: the whole model learns places with the supervised contrastive loss."""
    import numpy as np
    import torch
    from tqdm import tqdm

    from dad_ros.train.augment import augment
    from dad_ros.train.pairs import TupleRule, make_places, mine_tuples, place_batches

    rule = TupleRule(recipe.positive_radius, recipe.positive_heading_deg,
                     recipe.negative_radius, 0.0, recipe.exclude_adjacent_s)
    places = make_places(mine_tuples(store.positions, store.stamps, store.sequence, rule,
                                     recipe.anchor_every, min_positives=recipe.min_positives))
    log({'stage': 'places', 'frames': len(store), 'places': len(places)})
    groups: list[dict[str, Any]] = [{'params': model.aggregator.parameters()},
                                    {'params': model.backbone.parameters(),
                                     'lr': recipe.backbone_lr}]
    opt = torch.optim.AdamW(groups, lr=recipe.head_lr, weight_decay=recipe.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _cosine(recipe.steps, recipe.warmup, False))
    rng = np.random.default_rng(recipe.seed)
    gen = torch.Generator().manual_seed(recipe.seed)
    batches: list[tuple[np.ndarray, np.ndarray]] = []
    losses = []
    model.train()
    for step in tqdm(range(1, recipe.steps + 1), desc='places', unit='step'):
        if not batches:
            batches = list(place_batches(places, recipe.places_per_batch, recipe.views,
                                         rng))[::-1]
        frames, labels = batches.pop()
        rgb, _ = store.gather(frames)
        x = augment(torch.from_numpy(rgb), gen, recipe.augment)
        with torch.autocast('cpu', dtype=torch.bfloat16, enabled=recipe.bf16):
            z = model.teacher(x)
        loss = supcon_loss(z.float(), torch.from_numpy(labels),
                           torch.from_numpy(store.positions[frames]), recipe.temperature,
                           recipe.negative_radius)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if step % 25 == 0:
            log({'stage': 'places', 'step': step, 'loss': float(np.mean(losses[-25:]))})


# --------------------------------------------------------------------------- all


def make_base(out: Path, recipe: BaseRecipe = RECIPE) -> Path:
    """Render, pretrain and train the base; returns the SALAD checkpoint it wrote.

    `out` holds data/ (the forests), cache/ (preprocessed frames), pretrain.ckpt (stage 1),
    salad.ckpt (the result) and log.jsonl. A rerun keeps the rendered forests and caches.
    """
    import torch

    from dad_ros.model import ModelConfig, build_model, load_salad, save_salad
    from dad_ros.util import atomic_write

    torch.set_num_threads(recipe.threads)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / 'recipe.json', json.dumps(asdict(recipe), indent=2) + '\n')
    log_file = (out / 'log.jsonl').open('w')
    t0 = time.perf_counter()

    def log(record: dict[str, Any]) -> None:
        record = {**record, 's': round(time.perf_counter() - t0, 1)}
        log_file.write(json.dumps(record) + '\n')
        log_file.flush()

    try:
        bags = render(recipe, out / 'data')
        config = ModelConfig(embed_dim=recipe.embed_dim, depth=recipe.depth,
                             num_clusters=recipe.num_clusters, cluster_dim=recipe.cluster_dim,
                             token_dim=recipe.token_dim, hidden=recipe.hidden, dropout=0.0)
        model = build_model(config, seed=recipe.seed)
        torch.manual_seed(recipe.seed)  # the pretraining heads' initialisation
        need_depth = recipe.dense_target == 'depth'
        pretrain(model, load_store(recipe, bags, out / 'cache', need_depth), recipe, log)
        save_salad(model, out / 'pretrain.ckpt')
        model = load_salad(out / 'pretrain.ckpt', dropout=0.0)
        train_places(model, load_store(recipe, bags, out / 'cache', False), recipe, log)
        path = save_salad(model, out / 'salad.ckpt')
        log({'done': str(path)})
    finally:
        log_file.close()
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Train the base into DIR and compare its fingerprint with the bundled file."""
    from dad_ros.model import load_salad

    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('out', type=Path, help='working folder (forests, caches, checkpoints)')
    p.add_argument('--against', type=Path, default=ROOT / 'models' / 'dad_ros_demo_salad.ckpt',
                   help='checkpoint whose fingerprint the result must equal')
    p.add_argument('--dense-target', choices=DENSE_TARGETS, default=RECIPE.dense_target,
                   help="stage 1's dense target; not 'depth' is another base (no --against)")
    p.add_argument('--fp32', action='store_true',
                   help='no bf16 autocast (another base; for CPUs without bf16 units)')
    args = p.parse_args(argv)
    recipe = replace(RECIPE, dense_target=args.dense_target, bf16=not args.fp32)
    made = load_salad(make_base(args.out.resolve(), recipe)).base_fingerprint
    print(f'trained:  {args.out / "salad.ckpt"}  fingerprint {made}')
    if args.against.exists() and recipe == RECIPE:
        bundled = load_salad(args.against).base_fingerprint
        same = 'identical' if made == bundled else 'DIFFERENT'
        print(f'bundled:  {args.against}  fingerprint {bundled}  ({same})')
        return 0 if made == bundled else 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
