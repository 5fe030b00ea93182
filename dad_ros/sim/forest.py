"""A procedural forest and an RGB-D camera that drives through it, for tests and the demo.

Why: there are no forest recordings on this machine, and place recognition needs data where
appearance alone is ambiguous while geometry tells places apart. Here bark, foliage and ground
textures come from a few repeating tiles, lighting, colour cast, season and fog change between
traversals, and only the layout of trunks and shrubs (fixed by the seed, with clusters and
clearings) is unique to a place.

Scene: a closed, winding path (a loop, so traversals revisit places and places 50+ m apart
exist), trunks of varied radius, lean and bark, shrubs, a canopy with sky gaps, ground with the
path worn into it. Rendering is vectorised ray casting in numpy from a level pinhole camera:
a near-vertical trunk's hit distance is the same down an image column, so trunks are intersected
per column in a few row bands (the bands carry the lean), after culling by the view frustum;
ground and canopy planes have closed-form depth per row. Depth is metric (optical-axis Z) with a
maximum range; sky and far pixels have no return (NaN).

Each forest is built and rendered in its own local frame (the loop around (0, 0)), and its
ground-truth poses are placed in one shared world frame at `world_origin(seed)`: forests of
different seeds lie kilometres apart, so traversals of several forests can be trained and
evaluated together without unrelated places looking like positives of each other.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dad_ros.data.frame import Frame, Intrinsics, Pose, yaw_to_quaternion
from dad_ros.errors import ConfigError
from dad_ros.util.jsontypes import JsonObject

#: Epoch of the first traversal's first frame; traversal i starts i days later.
EPOCH = 1_700_000_000.0
#: Forests sit on a world grid of this pitch (metres), one cell per seed (see world_origin).
WORLD_PITCH = 5000.0
WORLD_COLUMNS = 100
#: Longest loop whose forest (path, trees and the camera's view) stays inside its grid cell.
MAX_PATH_LENGTH = 10_000.0
KINDS = ('forward', 'reverse', 'partial')
LAYOUTS = ('forest', 'plantation')
SPECIES = ('classic', 'varied')
FRAME_ID = 'camera_color_optical_frame'


# ----------------------------------------------------------------------------------- textures


def tileable_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int],
                   octaves: int = 3) -> NDArray[np.float32]:
    """Smooth value noise in [0, 1] that wraps around both axes (float32 [h, w])."""
    import cv2

    h, w = shape
    out = np.zeros(shape, dtype=np.float32)
    amplitude, total = 1.0, 0.0
    for octave in range(octaves):
        cy, cx = cells[0] * 2 ** octave, cells[1] * 2 ** octave
        if cy > h or cx > w:
            break
        grid = rng.random((cy, cx), dtype=np.float32)
        pad = 2
        padded = np.pad(grid, pad, mode='wrap')
        sy, sx = h / cy, w / cx
        big = cv2.resize(padded, (round((cx + 2 * pad) * sx), round((cy + 2 * pad) * sy)),
                         interpolation=cv2.INTER_CUBIC)
        oy, ox = round(pad * sy), round(pad * sx)
        out += amplitude * big[oy:oy + h, ox:ox + w]
        total += amplitude
        amplitude *= 0.5
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


# ------------------------------------------------------------------------------------ camera


@dataclass(frozen=True)
class Camera:
    """A level pinhole camera (square pixels, principal point at the centre).

    The default 69 degree horizontal field of view is that of a common RGB-D camera's colour
    stream (RealSense D435); fx follows from it and the width.
    """

    width: int = 320
    height: int = 240
    hfov_deg: float = 69.0
    mount_height: float = 1.5

    @property
    def fx(self) -> float:
        """Focal length in pixels."""
        return self.width / (2.0 * math.tan(math.radians(self.hfov_deg) / 2.0))

    @property
    def cx(self) -> float:
        """Principal point column."""
        return self.width / 2.0

    @property
    def cy(self) -> float:
        """Principal point row."""
        return self.height / 2.0

    def matrix(self) -> NDArray[np.float64]:
        """3x3 intrinsic matrix K (principal point in the renderer's corner convention)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fx, self.cy], [0, 0, 1.0]])

    def intrinsics(self) -> Intrinsics:
        """The intrinsics in OpenCV / CameraInfo pixel convention.

        The renderer casts pixel column u through (u + 0.5 - cx) / fx (pixel corners at
        integers); OpenCV and `CameraInfo.k` put pixel centres at integers, so their principal
        point is half a pixel less.
        """
        return Intrinsics(fx=self.fx, fy=self.fx, cx=self.cx - 0.5, cy=self.cy - 0.5,
                          width=self.width, height=self.height)


# -------------------------------------------------------------------------------- appearance


@dataclass(frozen=True)
class Appearance:
    """Lighting and season of one traversal (geometry never changes with it)."""

    sun_azimuth: float = 0.8
    sun_elevation: float = 0.8
    sun_intensity: float = 1.0
    ambient: float = 0.35
    shadow_strength: float = 0.55
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    foliage: tuple[float, float, float] = (0.22, 0.42, 0.14)
    fog_distance: float = 120.0
    fog_color: tuple[float, float, float] = (0.72, 0.74, 0.76)
    sky_color: tuple[float, float, float] = (0.62, 0.72, 0.86)
    exposure: float = 1.0
    gamma: float = 1.0

    @classmethod
    def for_traversal(cls, seed: int, index: int) -> Appearance:
        """Traversal 0 is a clear summer day; later ones vary every appearance factor."""
        if index == 0:
            return cls()
        rng = np.random.default_rng([seed, index, 7])
        season = float(rng.random())
        summer, autumn = np.array([0.22, 0.42, 0.14]), np.array([0.55, 0.42, 0.12])
        foliage = (1 - season) * summer + season * autumn
        return cls(
            sun_azimuth=float(rng.uniform(0, 2 * math.pi)),
            sun_elevation=float(rng.uniform(0.25, 1.2)),
            sun_intensity=float(rng.uniform(0.55, 1.3)),
            ambient=float(rng.uniform(0.2, 0.45)),
            shadow_strength=float(rng.uniform(0.3, 0.75)),
            cast=_rgb3(rng.uniform(0.82, 1.18, 3)),
            foliage=_rgb3(foliage * rng.uniform(0.85, 1.15, 3)),
            fog_distance=float(np.exp(rng.uniform(np.log(12.0), np.log(100.0)))),
            fog_color=_rgb3(rng.uniform(0.45, 0.8) * (0.7 + 0.3 * foliage / foliage.max())
                            + rng.uniform(-0.04, 0.04, 3)),
            sky_color=_rgb3(np.array([0.62, 0.72, 0.86]) * rng.uniform(0.7, 1.2)),
            exposure=float(rng.uniform(0.6, 1.4)),
            gamma=float(rng.uniform(0.65, 1.5)),
        )


def _rgb3(values: NDArray[np.float64]) -> tuple[float, float, float]:
    r, g, b = (float(v) for v in values)
    return r, g, b


# ------------------------------------------------------------------------------------ forest


def world_origin(seed: int) -> tuple[float, float]:
    """Where forest `seed`'s local (0, 0) lies in the shared world frame (metres).

    Why: every forest's loop is built around its own (0, 0); without an offset the loops of
    two forests would overlap in the world frame and a trainer would pair unrelated places as
    positives. Seeds map one-to-one onto the cells of a 5 km grid (100 columns), so distinct
    seeds never share a cell and seed 0 stays at the origin. A loop of at most 10 km spans
    less than 2.3 km from its centre, its view included, so neighbouring forests never meet.
    """
    if seed < 0:
        raise ConfigError(f'forest seed must be >= 0, got {seed}')
    row, col = divmod(int(seed), WORLD_COLUMNS)
    return col * WORLD_PITCH, row * WORLD_PITCH



@dataclass
class _Raster:
    """A world-aligned grid: value at (x, y) is data[(y - y0) / res, (x - x0) / res]."""

    data: NDArray[np.float32]
    x0: float
    y0: float
    res: float

    def sample(self, x: NDArray[np.float32 | np.float64],
               y: NDArray[np.float32 | np.float64]) -> NDArray[np.float32]:
        h, w = self.data.shape[:2]
        col = np.clip(((x - self.x0) / self.res).astype(np.int32), 0, w - 1)
        row = np.clip(((y - self.y0) / self.res).astype(np.int32), 0, h - 1)
        return self.data[row, col]


class Forest:
    """A seed-fixed forest around a closed winding path.

    Geometry, `path_point` and `render` work in the forest's local frame (the loop around
    (0, 0)); `pose_at` gives ground truth in the world frame, shifted by `origin`.

    Args:
        seed: fixes the path shape, every tree, shrub, texture and the canopy.
        path_length: length of the loop in metres.
        tree_spacing: mean spacing of the jittered tree grid, metres (clusters and clearings
            modulate it); in a plantation, the row and column spacing of the lattice.
        max_range: depth beyond this (metres) is reported as no return.
        layout: 'forest' (natural, the default) or 'plantation': trunks of one species on a
            square lattice with few gaps, so views a whole number of rows apart look alike
            (the hard case for loop-closure verification).
        detail: amplitude (0-1.5) of fine, world-anchored surface texture (bark grain unique
            to each trunk, ground grit, leaves that stick to the surface). 0, the default,
            renders exactly what earlier versions did; local-feature matching (SIFT) needs
            detail, because the default tiles are smooth and shrubs and canopy use
            screen-locked texture coordinates. With detail, shrubs also keep their
            world-fixed outline (by default their top edge turns with the camera).
        species: 'classic' (4 bark types, the default) or 'varied': three more bark species
            (birch-like pale bark with dark lenticels, pine-like plates, smooth grey beech) and
            moss and stone patches on the ground, drawn from their own random stream (the
            classic forest of a seed is unchanged). A plantation stays one species.
        undergrowth: density (0-1) of extra low ferns and saplings between the trees, from
            their own random stream; 0 (the default) adds none.

    """

    path_half_width = 1.2
    canopy_height = 11.0
    far = 60.0

    def __init__(self, seed: int = 0, path_length: float = 200.0, tree_spacing: float = 4.0,
                 max_range: float = 40.0, *, layout: str = 'forest', detail: float = 0.0,
                 species: str = 'classic', undergrowth: float = 0.0) -> None:
        if layout not in LAYOUTS:
            raise ConfigError(f'unknown forest layout {layout!r} (choose from {LAYOUTS})')
        if species not in SPECIES:
            raise ConfigError(f'unknown forest species {species!r} (choose from {SPECIES})')
        if not 0.0 <= undergrowth <= 1.0:
            raise ConfigError(f'undergrowth must be within 0-1, got {undergrowth}')
        if not 0.0 <= detail <= 1.5:
            raise ConfigError(f'detail must be within 0-1.5, got {detail}')
        if not 30 <= path_length <= MAX_PATH_LENGTH:
            raise ConfigError(f'path_length must be within 30-{MAX_PATH_LENGTH:g} m, got '
                              f'{path_length}')
        if not 1.5 <= tree_spacing <= 20:
            raise ConfigError(f'tree_spacing must be within 1.5-20 m, got {tree_spacing}')
        self.seed = int(seed)
        self.origin = world_origin(self.seed)
        self.path_length = float(path_length)
        self.max_range = float(max_range)
        self.layout = layout
        self.detail = float(detail)
        rng = np.random.default_rng([self.seed, 1])
        self._make_path(rng)
        self._make_rasters(rng)
        if layout == 'plantation':
            self._make_plantation(rng, tree_spacing)
        else:
            self._make_trees(rng, tree_spacing)
        self._make_textures(rng)
        self.species = species
        self.undergrowth = float(undergrowth)
        if species == 'varied':  # own streams: the classic forest's draws stay as they were
            self._make_species(np.random.default_rng([self.seed, 15]))
        if self.undergrowth > 0:
            self._make_undergrowth(np.random.default_rng([self.seed, 13]))
        if self.detail > 0:  # its own stream: the default forest's random draws stay as they were
            self._make_detail(np.random.default_rng([self.seed, 9]))
        self._shadow_cache: dict[Appearance, _Raster] = {}

    # -- construction -----------------------------------------------------------------------------

    def _make_path(self, rng: np.random.Generator) -> None:
        a2, a3 = rng.uniform(0.14, 0.24), rng.uniform(0.06, 0.13)
        p2, p3 = rng.uniform(0, 2 * math.pi, 2)
        theta = np.linspace(0, 2 * math.pi, 4097)[:-1]
        r = 1 + a2 * np.sin(2 * theta + p2) + a3 * np.sin(3 * theta + p3)
        xy = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
        seg = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
        xy *= self.path_length / seg.sum()
        seg *= self.path_length / seg.sum()
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        closed = np.vstack([xy, xy[:1]])
        n = int(self.path_length / 0.1)
        s = np.linspace(0, self.path_length, n, endpoint=False)
        self.path = np.stack([np.interp(s, arc, closed[:, 0]), np.interp(s, arc, closed[:, 1])],
                             axis=1)
        self._path_step = self.path_length / n
        ahead = np.roll(self.path, -10, axis=0) - np.roll(self.path, 10, axis=0)
        self._headings = np.unwrap(np.arctan2(ahead[:, 1], ahead[:, 0]))

    def _make_rasters(self, rng: np.random.Generator) -> None:
        import cv2

        margin = self.far + 5
        lo = self.path.min(axis=0) - margin
        hi = self.path.max(axis=0) + margin
        self.bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        res = 0.2
        w, h = (int(math.ceil(v)) for v in (hi - lo) / res)
        mask = np.full((h, w), 255, dtype=np.uint8)
        pts = np.round((self.path - lo) / res).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(mask, [pts], isClosed=True, color=0, thickness=1)
        dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5).astype(np.float32) * res
        self.path_distance = _Raster(dist, float(lo[0]), float(lo[1]), res)
        cres = 0.5
        cw, ch = int(math.ceil(w * res / cres)), int(math.ceil(h * res / cres))
        size = max(cw, ch)
        size = int(math.ceil(size / 64) * 64)
        canopy = tileable_noise(rng, (size, size), (size // 32, size // 32), octaves=3)
        cover = np.clip((canopy - 0.22) * 5.0, 0.0, 1.0)
        self.canopy = _Raster(cover.astype(np.float32), float(lo[0]), float(lo[1]), cres)
        density = tileable_noise(rng, (size, size), (size // 64, size // 64), octaves=2)
        self._density = _Raster(density, float(lo[0]), float(lo[1]), cres)

    def _make_trees(self, rng: np.random.Generator, spacing: float) -> None:
        x0, y0, x1, y1 = self.bounds
        gx = np.arange(x0, x1, spacing)
        gy = np.arange(y0, y1, spacing)
        cx, cy = (a.reshape(-1) for a in np.meshgrid(gx, gy))
        x = cx + rng.uniform(0.1, 0.9, cx.size) * spacing
        y = cy + rng.uniform(0.1, 0.9, cy.size) * spacing
        radius = 0.07 + 0.45 * rng.beta(2.0, 5.0, x.size)
        keep_p = np.clip(0.15 + 1.0 * self._density.sample(x, y), 0.05, 0.97)
        keep = (rng.random(x.size) < keep_p)
        keep &= self.path_distance.sample(x, y) > self.path_half_width + radius + 0.3
        lean_dir = rng.uniform(0, 2 * math.pi, x.size)
        lean_mag = np.clip(np.abs(rng.normal(0, 0.05, x.size)), 0, 0.15)
        self.trunks = {
            'x': x[keep].astype(np.float32), 'y': y[keep].astype(np.float32),
            'r': radius[keep].astype(np.float32),
            'lx': (lean_mag * np.cos(lean_dir))[keep].astype(np.float32),
            'ly': (lean_mag * np.sin(lean_dir))[keep].astype(np.float32),
            'bark': rng.integers(0, 4, x.size)[keep],
            'tint': rng.uniform(0.8, 1.15, x.size)[keep].astype(np.float32),
        }
        sx = np.repeat(x, 2) + rng.normal(0, spacing / 2, 2 * x.size)
        sy = np.repeat(y, 2) + rng.normal(0, spacing / 2, 2 * y.size)
        sr = rng.uniform(0.25, 0.8, sx.size)
        sh = rng.uniform(0.3, 1.25, sx.size)
        self.shrubs = self._shrubs(rng, sx, sy, sr, sh, rng.random(sx.size) < 0.3)

    def _shrubs(self, rng: np.random.Generator, x: NDArray[np.float64], y: NDArray[np.float64],
                r: NDArray[np.float64], h: NDArray[np.float64], keep: NDArray[np.bool_],
                clearance: float = 0.2) -> dict[str, NDArray[np.float32]]:
        """The drawn shrubs that `keep` selects and that stand clear of the path, with phases."""
        keep = keep & (self.path_distance.sample(x, y) > self.path_half_width + r + clearance)
        return {'x': x[keep].astype(np.float32), 'y': y[keep].astype(np.float32),
                'r': r[keep].astype(np.float32), 'h': h[keep].astype(np.float32),
                'phase': rng.uniform(0, 2 * math.pi, int(keep.sum())).astype(np.float32)}

    def _make_plantation(self, rng: np.random.Generator, spacing: float) -> None:
        """Trunks of one species on a square lattice (x0 + (i + 0.5) * spacing), few gaps."""
        x0, y0, x1, y1 = self.bounds
        self.lattice = (x0 + 0.5 * spacing, y0 + 0.5 * spacing, float(spacing))
        gx = np.arange(x0, x1, spacing) + 0.5 * spacing
        gy = np.arange(y0, y1, spacing) + 0.5 * spacing
        cx, cy = (a.reshape(-1) for a in np.meshgrid(gx, gy))
        x = cx + rng.normal(0, 0.03, cx.size)
        y = cy + rng.normal(0, 0.03, cy.size)
        radius = rng.uniform(0.12, 0.16, x.size)
        keep = rng.random(x.size) > 0.03
        keep &= self.path_distance.sample(x, y) > self.path_half_width + radius + 0.3
        lean_dir = rng.uniform(0, 2 * math.pi, x.size)
        lean_mag = np.abs(rng.normal(0, 0.01, x.size))
        self.trunks = {
            'x': x[keep].astype(np.float32), 'y': y[keep].astype(np.float32),
            'r': radius[keep].astype(np.float32),
            'lx': (lean_mag * np.cos(lean_dir))[keep].astype(np.float32),
            'ly': (lean_mag * np.sin(lean_dir))[keep].astype(np.float32),
            'bark': np.ones(int(keep.sum()), dtype=np.int64),
            'tint': rng.uniform(0.95, 1.05, x.size)[keep].astype(np.float32),
        }
        # undergrowth is cleared in a plantation: a few low shrubs between the rows
        sx = cx + 0.5 * spacing + rng.normal(0, spacing / 6, cx.size)
        sy = cy + 0.5 * spacing + rng.normal(0, spacing / 6, cy.size)
        sr = rng.uniform(0.2, 0.5, sx.size)
        sh = rng.uniform(0.2, 0.6, sx.size)
        self.shrubs = self._shrubs(rng, sx, sy, sr, sh, rng.random(sx.size) < 0.08)

    def _make_detail(self, rng: np.random.Generator) -> None:
        """Fine texture tiles and per-trunk texture offsets (only when `detail` > 0).

        Spots with sharp edges (thresholded noise) rather than smooth noise: leaf litter,
        stones, lichen and knots are what local features lock on to in a real forest. The
        ground tiles are tens of metres wide, so no pattern repeats within a view.
        """
        def spots(shape: tuple[int, int], cells: tuple[int, int]) -> NDArray[np.float32]:
            noise = tileable_noise(rng, shape, cells, octaves=2)
            return np.clip((noise - 0.5) * 4.0, -1.0, 1.0).astype(np.float32)

        self.ground_fine = spots((1024, 1024), (256, 256))   # 2.5 cm texels: 10 cm spots
        self.ground_mid = spots((1024, 1024), (256, 256))    # 7.5 cm texels: 30 cm tufts
        self.ground_coarse = spots((512, 512), (64, 64))     # 10 cm texels: 80 cm patches
        # bark tiles taller than a trunk's visible part and about as wide as its girth, each
        # trunk at its own offset: no two trunks show the same bark (shared tiles made every
        # trunk match every other one, shifted)
        self.bark_fine = spots((512, 128), (128, 32))         # 2 x 1.5 cm texels: 6-8 cm
        self.bark_coarse = spots((256, 64), (32, 8))          # 5 x 3 cm texels: 25-40 cm
        n = self.trunks['x'].size
        self.trunk_offset = rng.integers(0, 512, (n, 4))
        self.leaf_fine = spots((128, 128), (32, 32))

    def _fine(self, tile: NDArray[np.float32], u: NDArray[np.float32], v: NDArray[np.float32],
              cell_m: float, footprint: NDArray[np.float32], strength: float
              ) -> NDArray[np.float32]:
        """Multiplicative detail factor of a tile, faded out where its cells shrink below 2 px.

        A poor man's mip-map: sampling a texture finer than the pixel grid aliases into noise
        that changes with every viewpoint, which is worse than no texture for matching.
        """
        rows, cols = tile.shape
        ui, vi = u.astype(np.int64), v.astype(np.int64)
        # Each tile-sized cell of the surface reads the tile at its own hashed offset: a plain
        # repeat (every 25.6 m for the finest ground layer) let SIFT verify places one period
        # apart as the same place.
        cell = (ui // cols) * 73856093 ^ (vi // rows) * 19349663
        n = tile[(vi + (cell >> 7)) % rows, (ui + cell) % cols]
        px = cell_m / np.maximum(footprint, 1e-6)
        fade = np.clip(px / 2.0 - 0.5, 0.0, 1.0)
        gain = np.float32(strength * self.detail)
        return (1.0 + gain * fade * n).astype(np.float32)

    def _make_textures(self, rng: np.random.Generator) -> None:
        # bark: ridges around the trunk (u), long along it (v); 4 types shared by all trees
        self.bark = np.stack([
            0.55 + 0.6 * tileable_noise(rng, (64, 64), (2, 16), octaves=3) for _ in range(4)])
        self.bark_colors = np.array([[0.36, 0.27, 0.2], [0.45, 0.4, 0.35], [0.3, 0.24, 0.2],
                                     [0.55, 0.5, 0.42]], dtype=np.float32)
        self.leaf = 0.5 + 0.8 * tileable_noise(rng, (64, 64), (8, 8), octaves=3)
        grass = tileable_noise(rng, (128, 128), (16, 16), octaves=3)
        litter = tileable_noise(rng, (128, 128), (8, 8), octaves=2)
        grass_col = np.array([0.26, 0.33, 0.13]) * (0.6 + 0.8 * grass[:, :, None])
        litter_col = np.array([0.4, 0.3, 0.19]) * (0.6 + 0.8 * litter[:, :, None])
        mix = np.clip(litter * 1.4 - 0.2, 0, 1)[:, :, None]
        self.ground_albedo = (mix * litter_col + (1 - mix) * grass_col).astype(np.float32)
        self.dirt_albedo = (np.array([0.5, 0.42, 0.32]) * (0.8 + 0.4 * grass[:, :, None])
                            ).astype(np.float32)

    def _make_species(self, rng: np.random.Generator) -> None:
        """Three more bark species and ground materials (`species='varied'`).

        Why: every trunk of the classic forest wears one of four similar brown noise barks,
        and the ground is grass and litter only; a real stand mixes pale, plated and smooth
        barks, moss and stones, which changes what SIFT finds and how often it repeats.
        """
        birch = 0.85 + 0.3 * tileable_noise(rng, (64, 64), (4, 4), octaves=2)
        lenticels = tileable_noise(rng, (64, 64), (32, 2), octaves=1) > 0.72  # dark dashes
        birch[lenticels] *= 0.3
        plates = tileable_noise(rng, (64, 64), (6, 4), octaves=2)
        pine = 0.5 + 0.7 * (np.abs(plates - 0.5) > 0.06)  # plates with dark cracks
        beech = 0.85 + 0.25 * tileable_noise(rng, (64, 64), (2, 2), octaves=3)
        extra = np.stack([birch, pine * (0.8 + 0.4 * plates), beech]).astype(np.float32)
        self.bark = np.concatenate([self.bark, extra]).astype(self.bark.dtype)
        self.bark_colors = np.concatenate([self.bark_colors, np.array(
            [[0.78, 0.76, 0.7], [0.5, 0.3, 0.2], [0.5, 0.5, 0.48]], dtype=np.float32)])
        n = self.bark.shape[0]
        t = self.trunks
        if self.layout == 'plantation':
            t['bark'] = np.full(t['bark'].shape, int(rng.integers(0, n)), dtype=np.int64)
        else:
            t['bark'] = rng.integers(0, n, t['bark'].size)
        moss = tileable_noise(rng, (128, 128), (12, 12), octaves=3)
        stones = tileable_noise(rng, (128, 128), (24, 24), octaves=2) > 0.7
        albedo = self.ground_albedo.copy()
        moss_col = np.array([0.2, 0.36, 0.1], dtype=np.float32) * (0.7 + 0.6 * moss[:, :, None])
        wet = np.clip(moss * 2.0 - 0.9, 0, 1)[:, :, None]
        albedo = wet * moss_col + (1 - wet) * albedo
        albedo[stones] = np.array([0.52, 0.52, 0.5], dtype=np.float32) * (
            0.8 + 0.4 * moss[stones][:, None])
        self.ground_albedo = albedo.astype(np.float32)

    def _make_undergrowth(self, rng: np.random.Generator) -> None:
        """Low ferns and saplings scattered off the path (`undergrowth` > 0), as small shrubs."""
        x0, y0, x1, y1 = self.bounds
        count = int(self.undergrowth * (x1 - x0) * (y1 - y0) / 6.0)
        x = rng.uniform(x0, x1, count)
        y = rng.uniform(y0, y1, count)
        r = rng.uniform(0.12, 0.4, count)
        h = rng.uniform(0.15, 0.8, count)
        low = self._shrubs(rng, x, y, r, h, np.ones(count, dtype=bool), clearance=0.1)
        self.shrubs = {name: np.concatenate([self.shrubs[name], low[name]]) for name in low}

    # -- geometry queries -------------------------------------------------------------------------

    def path_point(self, s: float | NDArray[np.float64]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Position [.., 2] and heading [..] (radians) of the path at arc length s (wraps)."""
        s = np.asarray(s, dtype=np.float64) % self.path_length
        f = s / self._path_step
        i0 = np.floor(f).astype(int) % len(self.path)
        i1 = (i0 + 1) % len(self.path)
        t = (f - np.floor(f))[..., None]
        pos = (1 - t) * self.path[i0] + t * self.path[i1]
        h0 = self._headings[i0]
        turn = np.remainder(self._headings[i1] - h0 + np.pi, 2 * np.pi) - np.pi
        heading = h0 + t[..., 0] * turn  # smooth in s, so odometry interpolates exactly
        return pos, heading

    def _shadows(self, look: Appearance) -> _Raster:
        """Ground raster for one sun: (path wear 0-1, lit factor 1 = full sun) per cell.

        Lit combines trunk shadows and the canopy's dapple; wear rides along so the ground
        shading needs one lookup.
        """
        import cv2

        cached = self._shadow_cache.get(look)
        if cached is not None:
            return cached
        base = self.path_distance
        h, w = base.data.shape
        lit = np.ones((h, w), dtype=np.float32)
        sun = np.array([math.cos(look.sun_azimuth), math.sin(look.sun_azimuth)])
        length = min(self.canopy_height / math.tan(max(look.sun_elevation, 0.1)), 40.0)
        t = self.trunks
        start = np.stack([(t['x'] - base.x0) / base.res, (t['y'] - base.y0) / base.res], axis=1)
        end = start - sun * length / base.res
        dark = 1.0 - look.shadow_strength
        for (ax, ay), (bx, by), r in zip(start, end, t['r'], strict=True):
            thickness = max(1, round(2 * r / base.res))
            cv2.line(lit, (round(ax), round(ay)), (round(bx), round(by)), dark, thickness)
        # canopy shadow: the canopy cover seen from the ground along the sun direction
        shift = -sun * length
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        wx = base.x0 + xs * base.res - shift[0]
        wy = base.y0 + ys * base.res - shift[1]
        cover = self.canopy.sample(wx, wy)
        lit = np.minimum(lit, 1.0 - 0.8 * look.shadow_strength * cover)
        worn = np.clip((self.path_half_width - base.data) / 0.5 + 0.5, 0, 1)
        raster = _Raster(np.stack([worn, lit], axis=2).astype(np.float32), base.x0, base.y0,
                         base.res)
        if len(self._shadow_cache) > 8:
            self._shadow_cache.clear()
        self._shadow_cache[look] = raster
        return raster

    def _sunflecks(self, look: Appearance, wx: NDArray[np.float32], wy: NDArray[np.float32],
                   height: NDArray[np.float32]) -> NDArray[np.float32]:
        """Direct-sun factor of points at `height`: the canopy cover their sun ray crosses."""
        reach = (self.canopy_height - height) / math.tan(max(look.sun_elevation, 0.1))
        reach = np.minimum(reach, 60.0)
        cover = self.canopy.sample(wx + math.cos(look.sun_azimuth) * reach,
                                   wy + math.sin(look.sun_azimuth) * reach)
        return 1.0 - 0.85 * look.shadow_strength * cover

    # -- rendering --------------------------------------------------------------------------------

    def render(self, x: float, y: float, yaw: float, camera: Camera | None = None,
               look: Appearance | None = None, depth_noise: float = 0.0,
               noise_seed: int = 0) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """Render the view from (x, y) at the camera's mount height, facing `yaw`.

        Args:
            x: camera position east, metres (world frame).
            y: camera position north, metres.
            yaw: heading of the optical axis about +z, radians.
            camera: intrinsics and mount height (default Camera()).
            look: lighting and season (default Appearance()).
            depth_noise: stereo-like depth noise, sigma = depth_noise * Z^2 (metres).
            noise_seed: seeds that noise (deterministic per frame).

        Returns:
            rgb uint8 [H, W, 3] and depth float32 [H, W] metres (NaN = no return).

        """
        cam = camera or Camera()
        look = look or Appearance()
        W, H = cam.width, cam.height  # noqa: N806
        f32 = np.float32
        fwd = np.array([math.cos(yaw), math.sin(yaw)], dtype=f32)
        right = np.array([math.sin(yaw), -math.cos(yaw)], dtype=f32)
        xn = ((np.arange(W, dtype=f32) + 0.5 - cam.cx) / cam.fx).astype(f32)
        yn = ((np.arange(H, dtype=f32) + 0.5 - cam.cy) / cam.fx).astype(f32)
        ch = f32(cam.mount_height)
        tan_half = W / 2 / cam.fx
        inf = f32(np.inf)
        sun = np.array([math.cos(look.sun_azimuth), math.sin(look.sun_azimuth)], dtype=f32)
        cos_el, sin_el = f32(math.cos(look.sun_elevation)), f32(math.sin(look.sun_elevation))
        light_amb, light_sun = f32(look.ambient), f32(look.sun_intensity)

        # ---- trunks: per column, in row bands that carry the lean ------------------------------
        t = self.trunks
        dx, dy = t['x'] - f32(x), t['y'] - f32(y)
        tz = dx * fwd[0] + dy * fwd[1]
        tx = dx * right[0] + dy * right[1]
        margin = t['r'] + 0.15 * self.canopy_height
        vis = (tz > -margin) & (tz < self.far) & (np.abs(tx) < tz * tan_half + margin)
        ids = np.nonzero(vis)[0]
        band = 12 if H % 12 == 0 else next(b for b in (10, 8, 6, 5, 4, 3, 2, 1) if H % b == 0)
        n_bands = H // band
        yb = yn.reshape(n_bands, band).mean(axis=1)
        z_t = np.full((n_bands, W), inf, dtype=f32)
        k_t = np.zeros((n_bands, W), dtype=np.int64)
        nxw = np.zeros((n_bands, W), dtype=f32)
        nyw = np.zeros((n_bands, W), dtype=f32)
        if ids.size:
            r = t['r'][ids]
            height = np.clip(ch - yb[:, None] * np.maximum(tz[ids], 0.1)[None, :], 0,
                             self.canopy_height)
            lx, ly = t['lx'][ids] * height, t['ly'][ids] * height
            a = tx[ids] + lx * right[0] + ly * right[1]          # [B, T] lateral centre
            c = tz[ids] + lx * fwd[0] + ly * fwd[1]               # [B, T] forward centre
            z_t, k = _column_hits(a, c, r, xn, cam)                # [B, W] each
            hit = k >= 0
            k = np.where(hit, k, 0)
            a_k = np.take_along_axis(a, k, axis=1)
            c_k = np.take_along_axis(c, k, axis=1)
            r_k = r[k]
            zs = np.where(hit, z_t, 0)
            n_lat = (xn * zs - a_k) / r_k
            n_fwd = (zs - c_k) / r_k
            nxw = n_lat * right[0] + n_fwd * fwd[0]
            nyw = n_lat * right[1] + n_fwd * fwd[1]
            k_t = ids[k]

        # ---- shrubs: nearest per column, with a height limit ------------------------------------
        s = self.shrubs
        dx, dy = s['x'] - f32(x), s['y'] - f32(y)
        sz = dx * fwd[0] + dy * fwd[1]
        sx = dx * right[0] + dy * right[1]
        svis = (sz > -s['r']) & (sz < 25.0) & (np.abs(sx) < sz * tan_half + s['r'])
        sids = np.nonzero(svis)[0]
        z_s_col = np.full(W, inf, dtype=f32)
        top_col = np.zeros(W, dtype=f32)
        ang_col = np.zeros(W, dtype=f32)
        r_col = np.ones(W, dtype=f32)
        if sids.size:
            r = s['r'][sids]
            quad_b = sx[sids][:, None] * xn + sz[sids][:, None]
            quad_c = sx[sids] ** 2 + sz[sids] ** 2 - r * r
            disc = quad_b * quad_b - (1 + xn * xn) * quad_c[:, None]
            with np.errstate(invalid='ignore'):
                z = (quad_b - np.sqrt(disc)) / (1 + xn * xn)
            z = np.where((disc >= 0) & (z > 0.05), z, inf)
            k = np.argmin(z, axis=0)
            z_s_col = z[k, np.arange(W)]
            hit = np.isfinite(z_s_col)
            kk = sids[k]
            zs = np.where(hit, z_s_col, 0)
            ang = np.arctan2(zs - sz[kk], xn * zs - sx[kk])
            if self.detail > 0:  # the angle around the shrub in world axes, not the camera's
                lat, ahead = xn * zs - sx[kk], zs - sz[kk]
                ang = np.arctan2(lat * right[1] + ahead * fwd[1], lat * right[0] + ahead * fwd[0])
            top_col = s['h'][kk] * (0.8 + 0.2 * np.cos(3 * ang + s['phase'][kk]))
            ang_col = (ang + s['phase'][kk]).astype(f32)
            r_col = s['r'][kk]

        # ---- per pixel depth of every surface -------------------------------------------------
        z_trunk = np.repeat(z_t, band, axis=0)                              # [H, W]
        z_shrub_raw = np.broadcast_to(z_s_col, (H, W))
        h_shrub = ch - yn[:, None] * np.where(np.isfinite(z_s_col), z_s_col, 0)[None, :]
        z_shrub = np.where((h_shrub >= 0) & (h_shrub <= top_col[None, :]), z_shrub_raw, inf)
        with np.errstate(divide='ignore'):
            z_ground_row = np.where(yn > 1e-4, ch / yn, inf).astype(f32)
            z_canopy_row = np.where(yn < -1e-4, (self.canopy_height - ch) / -yn, inf).astype(f32)
        z_ground = np.broadcast_to(z_ground_row[:, None], (H, W))
        above = yn < -1e-4
        # canopy coverage where the ray meets the canopy plane
        z_can = np.full((H, W), inf, dtype=f32)
        cov = np.zeros((H, W), dtype=f32)
        if above.any():
            zr = np.minimum(z_canopy_row[above], self.far * 3)[:, None]
            wx = x + zr * (fwd[0] + xn * right[0])
            wy = y + zr * (fwd[1] + xn * right[1])
            cov_a = self.canopy.sample(wx, wy)
            cov[above] = cov_a
            z_can[above] = np.where(cov_a > 0.5, zr, inf)
        z = z_trunk.copy()
        cls = np.zeros((H, W), dtype=np.int8)
        for label, surface in ((1, z_shrub), (2, z_ground), (3, z_can)):
            closer = surface < z
            z[closer] = surface[closer]
            cls[closer] = label
        sky = ~np.isfinite(z)
        cls[sky] = 4

        # ---- shading ----------------------------------------------------------------------------
        rgb = np.empty((H, W, 3), dtype=f32)
        foliage = np.array(look.foliage, dtype=f32)
        rows = np.arange(H)[:, None]
        cols = np.arange(W)[None, :]
        # trunks
        m = cls == 0
        if m.any():
            kpix = np.repeat(k_t, band, axis=0)[m]
            lam = np.repeat(np.maximum(0, nxw * sun[0] + nyw * sun[1]), band, axis=0)[m]
            zp = z_trunk[m]
            hgt = ch - np.broadcast_to(yn[:, None], (H, W))[m] * zp
            nx, ny = np.repeat(nxw, band, axis=0)[m], np.repeat(nyw, band, axis=0)[m]
            around = np.arctan2(ny, nx) * t['r'][kpix]
            if self.detail > 0:
                off = self.trunk_offset[kpix]
                u = ((around / 0.025).astype(np.int32) + off[:, 0]) & 63
                v = ((hgt / 0.04).astype(np.int32) + off[:, 1]) & 63
            else:
                u = (around / 0.025).astype(np.int32) & 63
                v = (hgt / 0.04).astype(np.int32) & 63
            tex = self.bark[t['bark'][kpix], v, u] * t['tint'][kpix]
            if self.detail > 0:
                tex *= self._fine(self.bark_fine, around / 0.015 + off[:, 2],
                                  hgt / 0.02 + off[:, 3], 0.07, zp / cam.fx, 0.4)
                tex *= self._fine(self.bark_coarse, around / 0.03 + off[:, 3],
                                  hgt / 0.05 + off[:, 2], 0.3, zp / cam.fx, 0.3)
            xp = np.broadcast_to(xn[None, :], (H, W))[m]
            fleck = self._sunflecks(look, x + zp * (fwd[0] + xp * right[0]),
                                    y + zp * (fwd[1] + xp * right[1]), hgt)
            light = light_amb + light_sun * cos_el * lam * fleck
            rgb[m] = self.bark_colors[t['bark'][kpix]] * (tex * light)[:, None]
        # shrubs
        m = cls == 1
        if m.any():
            hgt = h_shrub[m]
            v = (hgt / 0.05).astype(np.int32) & 63
            light = light_amb + 0.6 * light_sun * sin_el
            if self.detail > 0:  # texture fixed to the shrub, not to the screen
                around = np.broadcast_to(ang_col * r_col, (H, W))[m]
                u = (around / 0.05).astype(np.int32) & 63
                leaf = self.leaf[v, u] * self._fine(
                    self.leaf_fine, around / 0.02, hgt / 0.02, 0.08,
                    np.broadcast_to(z_s_col, (H, W))[m] / cam.fx, 0.4)
            else:
                u = np.broadcast_to(cols, (H, W))[m] & 63
                leaf = self.leaf[v, u]
            rgb[m] = (foliage * 0.8) * (leaf * light)[:, None]
        # ground
        m = cls == 2
        if m.any():
            zp = z[m]
            xp = np.broadcast_to(xn[None, :], (H, W))[m]
            wx = x + zp * (fwd[0] + xp * right[0])
            wy = y + zp * (fwd[1] + xp * right[1])
            gu = (wx / 0.05).astype(np.int32) & 127
            gv = (wy / 0.05).astype(np.int32) & 127
            albedo = self.ground_albedo[gv, gu]
            if self.detail > 0:
                # pixel footprint on the ground: the mean of across (Z/f) and along (Z^2/f h)
                foot = zp / cam.fx * np.sqrt(np.maximum(1.0, zp / ch))
                albedo = albedo * (
                    self._fine(self.ground_fine, wx / 0.025, wy / 0.025, 0.1, foot, 0.4)
                    * self._fine(self.ground_mid, wx / 0.075, wy / 0.075, 0.3, foot, 0.35)
                    * self._fine(self.ground_coarse, wx / 0.1, wy / 0.1, 0.8, foot, 0.25)
                )[:, None]
            worn_lit = self._shadows(look).sample(wx, wy)          # [N, 2]: path wear, sun
            albedo += worn_lit[:, :1] * (self.dirt_albedo[gv, gu] - albedo)
            light = light_amb + light_sun * sin_el * worn_lit[:, 1]
            rgb[m] = albedo * light[:, None]
        # canopy
        m = cls == 3
        if m.any():
            if self.detail > 0:  # leaves stay where they are on the canopy plane
                zc = np.minimum(z_canopy_row, self.far * 3)[:, None]
                cu = np.broadcast_to(x + zc * (fwd[0] + xn * right[0]), (H, W))[m]
                cv = np.broadcast_to(y + zc * (fwd[1] + xn * right[1]), (H, W))[m]
                u = (cu / 0.15).astype(np.int32) & 63
                v = (cv / 0.15).astype(np.int32) & 63
            else:
                u = np.broadcast_to(cols, (H, W))[m] & 63
                v = np.broadcast_to(rows, (H, W))[m] & 63
            light = 0.7 * light_amb + 0.25 * light_sun
            rgb[m] = (foliage * 0.7) * (self.leaf[v, u] * light)[:, None]
        if sky.any():
            glow = min(1.2, 0.6 + 0.5 * look.sun_intensity)
            rgb[sky] = np.array(look.sky_color, dtype=f32) * glow
        # fog / haze and colour cast
        zf = np.where(sky, self.far * 2, z)
        keep = np.exp(-zf / f32(look.fog_distance))[:, :, None].astype(f32)
        rgb = rgb * keep + np.array(look.fog_color, dtype=f32) * (1 - keep)
        rgb *= np.array(look.cast, dtype=f32) * f32(look.exposure * 255.0)
        out = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        if look.gamma != 1.0:  # response curve as a lookup table: cheaper than a power per pixel
            lut = np.arange(256, dtype=np.float64) / 255.0
            out = np.rint(255.0 * lut ** (1.0 / look.gamma)).astype(np.uint8)[out]

        depth = z.astype(f32, copy=True)
        if depth_noise > 0:
            rng = np.random.default_rng([self.seed, noise_seed, 3])
            finite = np.isfinite(depth)
            noise = rng.standard_normal(depth.shape, dtype=f32) * f32(depth_noise)
            depth[finite] += noise[finite] * depth[finite] ** 2
        with np.errstate(invalid='ignore'):
            depth[~(depth <= self.max_range) | (depth <= 0)] = np.nan
        return out, depth


def _column_hits(a: NDArray[np.float32], c: NDArray[np.float32], r: NDArray[np.float32],
                 xn: NDArray[np.float32], cam: Camera
                 ) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Nearest circle hit per (band, column), testing each circle only on the columns it spans.

    Args:
        a: [B, T] lateral centre of each trunk per row band (camera frame, metres, + = right).
        c: [B, T] forward centre.
        r: [T] radius.
        xn: [W] normalised column coordinates (ray = (xn, 1) * Z).
        cam: the camera (for fx, cx).

    Returns:
        z [B, W] forward distance of the nearest hit (inf: none) and k [B, W] the index of the
        trunk hit (-1: none).

    """
    n_bands, n_trunks = a.shape
    width = xn.size
    dist = np.hypot(a, c)
    phi = np.arctan2(a, c)
    with np.errstate(invalid='ignore'):
        delta = np.where(dist > r, np.arcsin(np.clip(r / np.maximum(dist, 1e-6), 0, 1)), np.pi)
    lo = np.clip(phi - delta, -1.5, 1.5)
    hi = np.clip(phi + delta, -1.5, 1.5)
    u0 = np.clip(np.floor(np.tan(lo) * cam.fx + cam.cx - 0.5), 0, width - 1).astype(np.int64)
    u1 = np.clip(np.ceil(np.tan(hi) * cam.fx + cam.cx - 0.5), 0, width - 1).astype(np.int64)
    ahead = (c + r > 0) & (phi + delta > -1.5) & (phi - delta < 1.5)
    counts = np.where(ahead & (u1 >= u0), u1 - u0 + 1, 0).reshape(-1)
    z_flat = np.full(n_bands * width, np.inf, dtype=np.float32)
    k_flat = np.full(n_bands * width, -1, dtype=np.int64)
    total = int(counts.sum())
    if total:
        pair = np.repeat(np.arange(counts.size), counts)
        start = np.cumsum(counts) - counts
        col = u0.reshape(-1)[pair] + (np.arange(total) - start[pair])
        trunk = pair % n_trunks
        ap, cp, rp, xp = a.reshape(-1)[pair], c.reshape(-1)[pair], r[trunk], xn[col]
        qa = 1 + xp * xp
        qb = ap * xp + cp
        disc = qb * qb - qa * (ap * ap + cp * cp - rp * rp)
        with np.errstate(invalid='ignore'):
            z = ((qb - np.sqrt(disc)) / qa).astype(np.float32)
        ok = (disc >= 0) & (z > 0.05)
        flat = (pair // n_trunks) * width + col
        np.minimum.at(z_flat, flat[ok], z[ok])
        win = ok & (z == z_flat[flat])
        k_flat[flat[win]] = trunk[win]
    return z_flat.reshape(n_bands, width), k_flat.reshape(n_bands, width)


# --------------------------------------------------------------------------------- traversals


@dataclass(frozen=True)
class Traversal:
    """One drive over the forest: where it starts, which way, how it looks, when."""

    index: int
    kind: str
    start: float
    direction: int
    speed: float
    t0: float
    appearance: Appearance = field(default_factory=Appearance)

    def as_dict(self) -> JsonObject:
        """JSON-friendly form for the ground-truth manifest."""
        return asdict(self)


def plan_traversal(forest: Forest, index: int, distance: float, speed: float = 2.0,
                   kind: str | None = None) -> Traversal:
    """Plan traversal `index` so that traversals overlap and revisit each other.

    0 drives forward from s=0, 1 the same stretch in reverse, 2 a forward run starting halfway
    along traversal 0 (partial overlap); the pattern then repeats with shifted starts. Each
    traversal gets its own appearance and starts one day after the previous one.
    """
    kind = kind or KINDS[index % 3]
    if kind not in KINDS:
        raise ConfigError(f'unknown traversal kind {kind!r} (choose from {KINDS})')
    shift = (index // 3) * 0.1 * forest.path_length
    if kind == 'forward':
        start, direction = shift, 1
    elif kind == 'reverse':
        start, direction = distance + shift, -1
    else:
        start, direction = distance / 2 + shift, 1
    return Traversal(index=index, kind=kind, start=float(start % forest.path_length),
                     direction=direction, speed=float(speed), t0=EPOCH + 86_400.0 * index,
                     appearance=Appearance.for_traversal(forest.seed, index))


def camera_pose(forest: Forest, trav: Traversal, t: float) -> tuple[float, float, float]:
    """Local (x, y, yaw) of the camera `t` s into a traversal, with lateral and heading wobble."""
    rng = np.random.default_rng([forest.seed, trav.index, 11])
    p1, p2, p3, p4 = rng.uniform(0, 2 * math.pi, 4)
    s = trav.start + trav.direction * trav.speed * t
    pos, heading = forest.path_point(s)
    if trav.direction < 0:
        heading = heading + math.pi
    bias = 0.0 if trav.index == 0 else float(rng.uniform(-0.7, 0.7))  # each run its own line
    lateral = bias + 0.35 * math.sin(2 * math.pi * t / 17.0 + p1) + 0.15 * math.sin(
        2 * math.pi * t / 5.3 + p2)
    normal = np.array([-math.sin(heading), math.cos(heading)])
    xy = pos + lateral * normal
    yaw = heading + math.radians(4.0) * math.sin(2 * math.pi * t / 7.1 + p3) + math.radians(
        1.5) * math.sin(2 * math.pi * t / 2.3 + p4)
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return float(xy[0]), float(xy[1]), float(yaw)


def pose_at(forest: Forest, trav: Traversal, stamp: float, camera: Camera | None = None) -> Pose:
    """Ground-truth camera pose (world frame, x forward / z up body axes) at an absolute stamp.

    The world position is the local one shifted by the forest's `origin`.
    """
    cam = camera or Camera()
    x, y, yaw = camera_pose(forest, trav, stamp - trav.t0)
    ox, oy = forest.origin
    return Pose(np.array([x + ox, y + oy, cam.mount_height]), yaw_to_quaternion(yaw))


def generate_traversal(forest: Forest, index: int = 0, frames: int = 100,
                       size: tuple[int, int] = (320, 240), fps: float = 5.0, speed: float = 2.0,
                       kind: str | None = None, camera: Camera | None = None,
                       depth_noise: float = 0.0008) -> Iterator[Frame]:
    """Render one traversal frame by frame (lazily: a long run never sits in memory).

    Frames carry the RGB stamp, ground-truth pose and index; depth is pixel-aligned with RGB.
    """
    if frames < 1:
        raise ConfigError(f'frames must be >= 1, got {frames}')
    if fps <= 0 or speed <= 0:
        raise ConfigError(f'fps and speed must be positive, got {fps} and {speed}')
    cam = camera or Camera(width=int(size[0]), height=int(size[1]))
    trav = plan_traversal(forest, index, (frames - 1) * speed / fps, speed, kind)
    intrinsics = cam.intrinsics()
    for k in range(frames):
        t = k / fps
        x, y, yaw = camera_pose(forest, trav, t)
        rgb, depth = forest.render(x, y, yaw, cam, trav.appearance, depth_noise=depth_noise,
                                   noise_seed=index * 1_000_003 + k)
        stamp = trav.t0 + t
        yield Frame(stamp=stamp, rgb=rgb, depth=depth, pose=pose_at(forest, trav, stamp, cam),
                    frame_id=FRAME_ID, index=k, intrinsics=intrinsics)


def traversal_name(prefix: str, index: int) -> str:
    """Folder / bag name of traversal `index` (1-based, WildCross style: 'S-01')."""
    return f'{prefix}-{index + 1:02d}'


def write_traversal(forest: Forest, index: int, out: Path, *, frames: int = 100,
                    size: tuple[int, int] = (320, 240), fps: float = 5.0, speed: float = 2.0,
                    fmt: str = 'rosbag', storage: str = 'sqlite3',
                    depth_encoding: str = '32FC1', depth_offset: float = 0.004,
                    odom_rate: float = 30.0, depth_noise: float = 0.0008,
                    progress: Callable[[Iterable[Frame]], Iterable[Frame]] | None = None) -> int:
    """Write one traversal as a rosbag2 or a WildCross sequence folder; returns frames.

    The bag holds RGB with its CameraInfo (/camera/color/camera_info), depth stamped
    `depth_offset` s later and /odom at `odom_rate` Hz
    (covering 0.2 s beyond the first and last frame), all written in time order.
    """
    cam = Camera(width=int(size[0]), height=int(size[1]))
    stream: Iterable[Frame] = generate_traversal(forest, index, frames, size, fps, speed,
                                                 camera=cam, depth_noise=depth_noise)
    if progress is not None:
        stream = progress(stream)
    if fmt == 'wildcross':
        from dad_ros.data.sequence import write_sequence

        return write_sequence(stream, out)
    if fmt != 'rosbag':
        raise ConfigError(f'unknown output format {fmt!r} (rosbag, wildcross)')
    from dad_ros.data.bagwrite import BagWriter

    trav = plan_traversal(forest, index, (frames - 1) * speed / fps, speed)
    odom_dt = 1.0 / odom_rate
    next_odom = trav.t0 - 0.2
    count = 0
    with BagWriter(out, storage=storage, depth_encoding=depth_encoding) as bag:
        for frame in stream:
            while next_odom < frame.stamp:
                bag.write_pose(next_odom, pose_at(forest, trav, next_odom, cam))
                next_odom += odom_dt
            bag.write_rgb(frame.stamp, frame.rgb, FRAME_ID)
            bag.write_camera_info(frame.stamp, cam.intrinsics(), FRAME_ID)
            assert frame.depth is not None  # the renderer always yields depth
            bag.write_depth(frame.stamp + depth_offset, frame.depth, FRAME_ID)
            count += 1
        end = trav.t0 + (frames - 1) / fps + 0.2
        while next_odom <= end:
            bag.write_pose(next_odom, pose_at(forest, trav, next_odom, cam))
            next_odom += odom_dt
    return count
