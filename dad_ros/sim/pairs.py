"""Generated RGB-D pairs with known relative pose: the proof that verification works.

True pairs revisit a place 0.5-4 m and up to 30 degrees apart, half of them under another
traversal's lighting, season and fog, with depth noise and holes. False pairs look alike but
share no surface: the same forest far apart, and in a plantation, places a whole number of
lattice rows apart facing along the rows (the views differ only in texture). Everything is
fixed by a pair's spec, so a set is reproducible from its seeds, and tuning seeds never mix
with held-out seeds.

The renderer is `dad_ros.sim.forest.Forest` with `detail` texture (its default tiles are too
smooth for local features, see docs/verify.md). A `Style` makes a set harder: the `hard`
preset adds bark species, ground materials and undergrowth to the forest, and per image motion
blur, exposure error, sensor noise and another depth sensor's model (`dad_ros.sim.sensor`);
the `default` style renders what earlier versions did. Poses are the body frame (x forward,
z up) at the camera's mount height; the camera's optical frame is `OPTICAL_IN_BODY` in it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from dad_ros.data.frame import Intrinsics
from dad_ros.util.jsontypes import JsonObject
from dad_ros.util.se3 import OPTICAL_IN_BODY, invert

if TYPE_CHECKING:
    from dad_ros.sim.forest import Forest

#: Forests already built, by (seed, layout): planning and rendering share them.
ForestCache = dict[tuple[int, str, str], 'Forest']

#: Forest seeds the defaults were tuned on, and seeds nothing was tuned on.
TUNING_SEEDS = {'forest': (11, 12, 13), 'plantation': (21, 22, 23)}
HELDOUT_SEEDS = {'forest': (31, 32, 33), 'plantation': (41, 42, 43)}
KINDS = ('true', 'far', 'alias')
PLANTATION_SPACING = 3.0
LOOKS = 6  # appearances drawn from Appearance.for_traversal(seed, 0..LOOKS-1)


@dataclass(frozen=True)
class Style:
    """How hard a generated set is: forest variety and per-image camera defects.

    Each pair draws its own defects (from its noise seed) within these bounds; both images of a
    pair come from one depth sensor (a robot revisits with the camera it had).

    Attributes:
        species: the forest's bark and ground variety ('classic' or 'varied').
        undergrowth: density of extra ferns and saplings (0-1).
        blur_px: motion-blur length of an image is uniform in [0, blur_px] pixels (at 640 px
            width; scaled with the image).
        exposure_stops: an image's exposure error is uniform in +-exposure_stops stops.
        read_noise_dn, shot_gain: sensor noise (`sensor.sensor_noise`), at most these; each
            image draws a fraction of them.
        depth_models: depth sensors a pair draws from (`sensor.DEPTH_MODELS`).

    """

    species: str = 'classic'
    undergrowth: float = 0.0
    blur_px: float = 0.0
    exposure_stops: float = 0.0
    read_noise_dn: float = 0.0
    shot_gain: float = 0.0
    depth_models: tuple[str, ...] = ('quadratic',)

    def __post_init__(self) -> None:
        from dad_ros.sim.sensor import DEPTH_MODELS

        unknown = [m for m in self.depth_models if m not in DEPTH_MODELS]
        if unknown or not self.depth_models:
            raise ValueError(f'unknown depth models {unknown} (choose from {DEPTH_MODELS})')


#: Named styles: `default` is the original generator, `hard` the harder, more varied one.
STYLES = {
    'default': Style(),
    'hard': Style(species='varied', undergrowth=0.5, blur_px=6.0, exposure_stops=0.8,
                  read_noise_dn=4.0, shot_gain=0.5,
                  depth_models=('quadratic', 'active_stereo', 'passive_stereo', 'tof')),
}


@dataclass(frozen=True)
class PairSpec:
    """Everything needed to render one pair.

    Attributes:
        id: unique name.
        seed: forest seed.
        layout: 'forest' or 'plantation'.
        kind: 'true' (a revisit), 'far' (same forest, 45+ m apart) or 'alias' (plantation
            views a whole number of lattice rows apart, the same heading modulo 90 degrees).
        match: (x, y, yaw) of the map keyframe's camera body (world, radians).
        query: (x, y, yaw) of the query's.
        match_look, query_look: traversal index of each image's appearance.
        noise_seed: seeds depth noise and holes.
        width, height: image size.
        style: name of the `Style` it is rendered with (`STYLES`).

    """

    id: str
    seed: int
    layout: str
    kind: str
    match: tuple[float, float, float]
    query: tuple[float, float, float]
    match_look: int
    query_look: int
    noise_seed: int
    width: int = 640
    height: int = 480
    style: str = 'default'

    @property
    def is_true(self) -> bool:
        """Whether the pair is a real revisit."""
        return self.kind == 'true'

    @property
    def same_look(self) -> bool:
        """Whether both images share lighting, season and fog."""
        return self.match_look == self.query_look

    def truth(self) -> NDArray[np.float64]:
        """Ground-truth T_match_query in the optical frames (X_match = T @ X_query)."""
        return invert(camera_pose(*self.match)) @ camera_pose(*self.query)

    def distance(self) -> float:
        """Distance between the two cameras, metres."""
        return float(math.hypot(self.query[0] - self.match[0], self.query[1] - self.match[1]))

    def yaw_difference_deg(self) -> float:
        """Absolute heading difference, degrees (0-180)."""
        d = (self.query[2] - self.match[2] + math.pi) % (2 * math.pi) - math.pi
        return abs(math.degrees(d))

    def as_dict(self) -> JsonObject:
        """JSON-friendly form."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> PairSpec:
        """Inverse of `as_dict`; a missing, unknown or mistyped field is a TypeError naming it."""
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise TypeError(f'unknown pair spec fields: {", ".join(unknown)}')
        spec = cls(id=_str(data, 'id'), seed=_int(data, 'seed'), layout=_str(data, 'layout'),
                   kind=_str(data, 'kind'), match=_place(data, 'match'),
                   query=_place(data, 'query'), match_look=_int(data, 'match_look'),
                   query_look=_int(data, 'query_look'), noise_seed=_int(data, 'noise_seed'))
        # optional fields (older pair files have no size or style): the defaults stay
        if 'width' in data:
            spec = replace(spec, width=_int(data, 'width'))
        if 'height' in data:
            spec = replace(spec, height=_int(data, 'height'))
        if 'style' in data:
            spec = replace(spec, style=_str(data, 'style'))
        return spec


def _field(data: Mapping[str, object], name: str) -> object:
    if name not in data:
        raise TypeError(f'pair spec has no field {name!r}')
    return data[name]


def _str(data: Mapping[str, object], name: str) -> str:
    value = _field(data, name)
    if not isinstance(value, str):
        raise TypeError(f'pair spec field {name} must be a string, not {value!r}')
    return value


def _int(data: Mapping[str, object], name: str) -> int:
    value = _field(data, name)
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f'pair spec field {name} must be an integer, not {value!r}')
    return value


def _place(data: Mapping[str, object], name: str) -> tuple[float, float, float]:
    """(x, y, yaw) from a JSON list of three numbers."""
    value = _field(data, name)
    if not isinstance(value, (list, tuple)) or len(value) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise TypeError(f'pair spec field {name} must be three numbers (x, y, yaw), '
                        f'not {value!r}')
    x, y, yaw = (float(v) for v in value)
    return x, y, yaw


@dataclass(frozen=True, eq=False)
class RenderedPair:
    """Images of one pair: RGB uint8, depth float32 metres (NaN invalid), shared intrinsics."""

    spec: PairSpec
    query_rgb: NDArray[np.uint8]
    query_depth: NDArray[np.float32]
    match_rgb: NDArray[np.uint8]
    match_depth: NDArray[np.float32]
    intrinsics: Intrinsics


def camera_pose(x: float, y: float, yaw: float, mount_height: float = 1.5) -> NDArray[np.float64]:
    """T_world_optical of a level camera whose body is at (x, y, mount_height) facing yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    body = np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, mount_height],
                     [0.0, 0.0, 0.0, 1.0]])
    return body @ OPTICAL_IN_BODY


# ----------------------------------------------------------------------------------- planning


def _style(name: str) -> Style:
    if name not in STYLES:
        raise ValueError(f'unknown pair style {name!r} ({tuple(STYLES)})')
    return STYLES[name]


def _forest(seed: int, layout: str, cache: ForestCache | None = None,
            style: str = 'default') -> Forest:
    from dad_ros.sim.forest import Forest

    key = (seed, layout, style)
    if cache is not None and key in cache:
        return cache[key]
    spacing = PLANTATION_SPACING if layout == 'plantation' else 4.0
    look = _style(style)
    forest = Forest(seed, path_length=200.0, tree_spacing=spacing, layout=layout, detail=1.0,
                    species=look.species, undergrowth=look.undergrowth)
    if cache is not None:
        cache[key] = forest
    return forest


def _clear(forest: Forest, x: float, y: float) -> bool:
    """Whether a camera at (x, y) stands free of trunks and shrubs (and inside the world)."""
    x0, y0, x1, y1 = forest.bounds
    if not (x0 + 5 < x < x1 - 5 and y0 + 5 < y < y1 - 5):
        return False
    t, s = forest.trunks, forest.shrubs
    if np.any(np.hypot(t['x'] - x, t['y'] - y) - t['r'] < 0.5):
        return False
    return not np.any(np.hypot(s['x'] - x, s['y'] - y) - s['r'] < 0.3)


def _near_path(forest: Forest, x: float, y: float, margin: float = 1.5) -> bool:
    dist = float(forest.path_distance.sample(np.array([x]), np.array([y]))[0])
    return dist < forest.path_half_width + margin


def _keyframe_pose(forest: Forest, rng: np.random.Generator) -> tuple[float, float, float]:
    """A camera on the path: lateral offset, heading wobble, a third driving the other way."""
    for _ in range(1000):
        pos, heading = forest.path_point(rng.uniform(0, forest.path_length))
        lateral = rng.uniform(-0.8, 0.8)
        x = float(pos[0] - math.sin(heading) * lateral)
        y = float(pos[1] + math.cos(heading) * lateral)
        yaw = float(heading) + math.radians(rng.uniform(-8, 8))
        if rng.random() < 0.3:
            yaw += math.pi
        if _clear(forest, x, y):
            return x, y, _wrap(yaw)
    raise RuntimeError('no free camera position on the path')  # pragma: no cover


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _looks(rng: np.random.Generator) -> tuple[int, int]:
    a = int(rng.integers(0, LOOKS))
    if rng.random() < 0.5:
        return a, a
    b = int(rng.integers(0, LOOKS - 1))
    return a, b + (b >= a)


def _true_query(forest: Forest, match: tuple[float, float, float], rng: np.random.Generator,
                max_distance: float, max_yaw_deg: float) -> tuple[float, float, float] | None:
    for _ in range(200):
        d = rng.uniform(0.5, max_distance)
        theta = rng.uniform(-math.pi, math.pi)
        x, y = match[0] + d * math.cos(theta), match[1] + d * math.sin(theta)
        if _near_path(forest, x, y) and _clear(forest, x, y):
            yaw = match[2] + math.radians(rng.uniform(-max_yaw_deg, max_yaw_deg))
            return x, y, _wrap(yaw)
    return None


def _far_query(forest: Forest, match: tuple[float, float, float],
               rng: np.random.Generator) -> tuple[float, float, float] | None:
    for _ in range(200):
        x, y, yaw = _keyframe_pose(forest, rng)
        if math.hypot(x - match[0], y - match[1]) >= 45.0:
            return x, y, yaw
    return None


def _alias_query(forest: Forest, match: tuple[float, float, float],
                 rng: np.random.Generator) -> tuple[float, float, float] | None:
    spacing = forest.lattice[2]
    for _ in range(500):
        i, j = (int(v) for v in rng.integers(-24, 25, 2))
        if not 45.0 <= math.hypot(i, j) * spacing <= 75.0:
            continue
        x, y = match[0] + i * spacing, match[1] + j * spacing
        if _clear(forest, x, y):
            yaw = match[2] + math.pi / 2 * int(rng.integers(0, 4)) + math.radians(
                rng.uniform(-3, 3))
            return x, y, _wrap(yaw)
    return None


def plan_pairs(seed: int, layout: str, n_true: int, n_false: int, *,
               size: tuple[int, int] = (640, 480), max_distance: float = 4.0,
               max_yaw_deg: float = 30.0, style: str = 'default') -> list[PairSpec]:
    """Specs of `n_true` revisits and `n_false` look-alike false pairs in one forest.

    In a plantation half the false pairs are lattice aliases, half far apart; in a forest all
    are far apart. Deterministic in its arguments. A non-default style's ids start with its
    initial (`hf31-true-000`), so sets of two styles never share an id.
    """
    from dad_ros.sim.forest import LAYOUTS

    if layout not in LAYOUTS:
        raise ValueError(f'unknown layout {layout!r} ({LAYOUTS})')
    forest = _forest(seed, layout, style=style)
    prefix = '' if style == 'default' else style[0]
    rng = np.random.default_rng([seed, 77, len(layout)])
    specs: list[PairSpec] = []
    wanted = [('true', n_true)]
    if layout == 'plantation':
        wanted += [('alias', n_false - n_false // 2), ('far', n_false // 2)]
    else:
        wanted += [('far', n_false)]
    for kind, count in wanted:
        made = 0
        while made < count:
            match = _keyframe_pose(forest, rng)
            if kind == 'true':
                query = _true_query(forest, match, rng, max_distance, max_yaw_deg)
            elif kind == 'far':
                query = _far_query(forest, match, rng)
            else:
                query = _alias_query(forest, match, rng)
            if query is None:
                continue
            a, b = _looks(rng)
            name = f'{prefix}{layout[0]}{seed}-{kind}-{made:03d}'
            specs.append(PairSpec(id=name, seed=seed, layout=layout, kind=kind, match=match,
                                  query=query, match_look=a, query_look=b,
                                  noise_seed=int(rng.integers(0, 2**31)), width=size[0],
                                  height=size[1], style=style))
            made += 1
    return specs


def plan_set(seeds: Mapping[str, tuple[int, ...]], n_true: int, n_false: int,
             size: tuple[int, int] = (640, 480), style: str = 'default') -> list[PairSpec]:
    """Specs of every seed of a set (e.g. TUNING_SEEDS)."""
    return [spec for layout, group in seeds.items() for seed in group
            for spec in plan_pairs(seed, layout, n_true, n_false, size=size, style=style)]


# ---------------------------------------------------------------------------------- rendering


def _holes(depth: NDArray[np.float32], rng: np.random.Generator) -> NDArray[np.float32]:
    """Sensor-like dropouts: a few elliptical holes and 1 % missing pixels."""
    import cv2

    h, w = depth.shape
    mask = np.zeros((h, w), np.uint8)
    scale = w / 320.0
    for _ in range(int(rng.integers(0, 6))):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.uniform(4, 30) * scale), int(rng.uniform(4, 30) * scale))
        cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
    out = depth.copy()
    out[(mask > 0) | (rng.random((h, w)) < 0.01)] = np.nan
    return out


def render_pair(spec: PairSpec, cache: ForestCache | None = None,
                depth_noise: float = 0.0008) -> RenderedPair:
    """Render both images of a pair (depth with noise sigma = depth_noise * Z^2 and holes)."""
    from dad_ros.sim.forest import Appearance, Camera

    forest = _forest(spec.seed, spec.layout, cache, spec.style)
    cam = Camera(width=spec.width, height=spec.height)
    style = _style(spec.style)
    sensor = sensor_of(spec)
    images = []
    for index, (pose, look) in enumerate(((spec.query, spec.query_look),
                                          (spec.match, spec.match_look))):
        rgb, depth = forest.render(*pose, cam, Appearance.for_traversal(spec.seed, look),
                                   depth_noise=depth_noise if sensor == 'quadratic' else 0.0,
                                   noise_seed=spec.noise_seed % 1_000_000 * 2 + index)
        if style != Style():
            rgb, depth = _defects(rgb, depth, cam.fx, style, sensor,
                                  np.random.default_rng([spec.noise_seed, index, 5]))
        rng = np.random.default_rng([spec.noise_seed, index])
        images.append((rgb, _holes(depth, rng)))
    (qr, qd), (mr, md) = images
    return RenderedPair(spec, qr, qd, mr, md, cam.intrinsics())


def sensor_of(spec: PairSpec) -> str:
    """The depth sensor model a pair is rendered with (drawn from its style's models)."""
    models = _style(spec.style).depth_models
    # the style's draws use their own stream: the default style's images stay as they were
    return models[int(np.random.default_rng([spec.noise_seed, 5]).integers(0, len(models)))]


def _defects(rgb: NDArray[np.uint8], depth: NDArray[np.float32], fx: float, style: Style,
             sensor: str, rng: np.random.Generator
             ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """One image's camera defects: depth sensor model, exposure, motion blur, noise."""
    from dad_ros.sim import sensor as sim

    if sensor == 'active_stereo':
        depth = sim.active_stereo(depth, rng, fx)
    elif sensor == 'passive_stereo':
        depth = sim.passive_stereo(depth, rgb, rng, fx)
    elif sensor == 'tof':
        depth = sim.tof(depth, rgb, rng)
    rgb = sim.exposure(rgb, float(rng.uniform(-style.exposure_stops, style.exposure_stops)))
    blur = float(rng.uniform(0.0, style.blur_px)) * rgb.shape[1] / 640.0
    # mostly sideways: a turning robot smears columns more than rows
    rgb = sim.motion_blur(rgb, blur, float(rng.normal(0.0, 0.35)))
    level = float(rng.uniform(0.25, 1.0))
    rgb = sim.sensor_noise(rgb, rng, style.read_noise_dn * level, style.shot_gain * level)
    return rgb, depth


def render_all(specs: Iterable[PairSpec], progress: bool = False,
               desc: str = 'render') -> Iterator[RenderedPair]:
    """Render specs in order, sharing each forest."""
    cache: ForestCache = {}
    items: Iterable[PairSpec] = specs
    if progress:
        from tqdm import tqdm

        items = tqdm(list(specs), desc=desc, unit='pair')
    for spec in items:
        yield render_pair(spec, cache)


def write_pairs(pairs: Iterable[RenderedPair], out: str | Path) -> Path:
    """Write pairs as files + `pairs.jsonl` (the `dad_ros verify --pairs` input) + `truth.jsonl`.

    RGB as PNG, depth as 16-bit millimetre PNG (0 = invalid, `depth_scale` 0.001). Returns the
    path of pairs.jsonl.
    """
    import cv2

    from dad_ros.data.images import metres_to_mm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines, truths = [], []
    for pair in pairs:
        spec, k = pair.spec, pair.intrinsics
        names = {}
        for role, rgb, depth in (('query', pair.query_rgb, pair.query_depth),
                                 ('match', pair.match_rgb, pair.match_depth)):
            rgb_path = out / f'{spec.id}_{role}_rgb.png'
            depth_path = out / f'{spec.id}_{role}_depth.png'
            cv2.imwrite(str(rgb_path), np.ascontiguousarray(rgb[:, :, ::-1]))
            cv2.imwrite(str(depth_path), metres_to_mm(depth))
            names[f'{role}_rgb'] = rgb_path.name
            names[f'{role}_depth'] = depth_path.name
        lines.append({'id': spec.id, **names, 'fx': k.fx, 'fy': k.fy, 'cx': k.cx, 'cy': k.cy,
                      'depth_scale': 0.001})
        truths.append({'id': spec.id, 'spec': spec.as_dict(),
                       'T_match_query': spec.truth().tolist()})
    path = out / 'pairs.jsonl'
    path.write_text(''.join(json.dumps(line) + '\n' for line in lines))
    (out / 'truth.jsonl').write_text(''.join(json.dumps(t) + '\n' for t in truths))
    return path
