"""A seeded procedural city rendered into the exact KITTI odometry layout.

``python -m data_prep.synthetic --out DIR [--sequences 00,01,...] [--frames N] [--seed S]
[--workers W] [--shake] [--exposure] [--style NAME]`` writes ``DIR/sequences/NN/{image_2/
NNNNNN.png, calib.txt, times.txt}`` and ``DIR/poses/NN.txt`` (camera-0 poses, KITTI convention:
the first camera-0 frame is the world frame), readable by `data_prep.kitti_layout.load_sequence`.

World (a right-handed "city" frame: X east, Y north, Z up, ground at Z = 0):
- A grid of roads at irregular spacings (70-130 m): two lanes plus parking strips (5.5 m half
  width), kerbs, 3 m sidewalks, lane markings (dashed centre line, edge lines, stop lines,
  zebra crossings), grass yards. The ground colour comes from three tileable multi-octave noise
  textures (2 cm, 16 cm and 1.6 m texels, with blobs and speckles) sampled with `cv2.remap` at a
  mip level chosen from the pixel footprint.
- Each block holds buildings along its sides (textured facades with window grids and shop
  fronts), parked cars, poles and trees; all are axis-aligned boxes generated lazily from a
  per-block seed, so any part of the city is reproducible on its own.
- Rendering is vectorised per pixel: ray-plane for the ground, ray-box slabs for the boxes within
  the cull radius that project into the view (each on its clipped screen rectangle, front to back,
  skipped when already hidden), a z-buffer, Lambert shading, distance fog into a sky with clouds.
- Trajectories: a car on the right lane of the road grid, driving a random route inside the
  sequence's own region of the city (training and test regions are 300 m apart), 90 degree turns
  with a smooth (sin^2) curvature profile, speeds 0-15 m/s with bounded acceleration and braking,
  stops at intersections, slight lateral wander and acceleration pitch; ``--shake`` adds
  NCLT-like pitch/roll vibration, ``--exposure`` frame-to-frame gain changes.
- Styles (``--style``, `STYLES`): named looks (palettes, texture scales, building/tree/pole/car
  densities, road markings) for held-out worlds: `default`, `suburb`, `industrial`. A style
  changes the images only; the road grid and the trajectories (poses) are the same.

Camera: KITTI-like image_2 (1241 x 376, fx = fy = 718.856, cx = 607.1928, cy = 185.2157), 1.65 m
above the ground, P2 with the real camera-2 baseline term. The ego origin is the camera-2 centre
(DESIGN.md); camera 0 sits at ``-t2`` in camera-2 coordinates, as in KITTI.

Generation is resumable and atomic: each sequence is rendered into ``sequences/.NN.partial`` and
renamed to ``sequences/NN`` once complete (with ``synthetic.json`` recording the parameters);
complete sequences with the same parameters are skipped on a rerun.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import shutil
import sys
import time

import cv2
import numpy as np

from data_prep import kitti_layout

# Bump when the world, the renderer or the trajectories change: recorded in synthetic.json so that
# caches written by an older generator are not mistaken for current ones.
GENERATOR_VERSION = 1

IMAGE_SIZE = (1241, 376)  # (W, H) of KITTI image_2 (sequences 00-02)
FX = FY = 718.856
CX, CY = 607.1928, 185.2157
# Camera-2 column of P2 as in real KITTI (fx * baseline and the small y, z offsets).
P2_COLUMN = (44.857, 0.2163, 0.002745)
P3_COLUMN = (-339.5242, 2.199936, 0.002729905)
P1_COLUMN = (-386.1448, 0.0, 0.0)
# Velodyne -> camera 0 of KITTI sequence 00 (written so that calib.txt has every KITTI field).
TR_VELO_TO_CAM = (4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
                  -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
                  9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01)
CAMERA_HEIGHT_M = 1.65
FRAME_RATE_HZ = 10.0

TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
TEST_SEQUENCES = ("09", "10")
SEQUENCES = TRAIN_SEQUENCES + TEST_SEQUENCES
# Frames per sequence (10 Hz). Test sequences drive >= 1 km each (checked by the tests), so every
# devkit segment length 100-800 m is scored; training sequences are shorter and spread over nine
# separate districts. See DESIGN.md (data_prep.synthetic) for the totals.
DEFAULT_FRAMES = {"00": 400, "01": 400, "02": 400, "03": 400, "04": 400, "05": 400, "06": 400,
                  "07": 400, "08": 400, "09": 1400, "10": 1400}
MIN_TEST_PATH_M = 1050.0

# Road cross-section (metres from the road centre line).
LANE_OFFSET_M = 1.75  # the car drives on the right lane
LANE_EDGE_M = 3.5  # edge line between the driving lane and the parking strip
ROAD_HALF_M = 5.5  # kerb
SIDEWALK_M = 3.0
BLOCK_INSET_M = ROAD_HALF_M + SIDEWALK_M  # block interior starts here
ROAD_SPACING_M = (70.0, 130.0)
NUM_ROADS = (17, 10)  # road lines along X (north-south roads) and along Y (east-west roads)
# Road-index rectangles (i0, i1, j0, j1) inclusive: a route only uses roads inside its rectangle.
# Training districts tile road columns 0-9, test districts use 12-16: >= 3 blocks (~300 m) apart.
REGIONS = {
    "00": (0, 3, 0, 3), "01": (3, 6, 0, 3), "02": (6, 9, 0, 3),
    "03": (0, 3, 3, 6), "04": (3, 6, 3, 6), "05": (6, 9, 3, 6),
    "06": (0, 3, 6, 9), "07": (3, 6, 6, 9), "08": (6, 9, 6, 9),
    "09": (12, 16, 0, 4), "10": (12, 16, 5, 9),
}

# Renderer.
NEAR_M = 0.1
GROUND_FAR_M = 600.0
CULL_BUILDING_M = 130.0
CULL_SMALL_M = 70.0
FOG_M = 450.0  # fog transmittance exp(-range / FOG_M)

# Materials (box kinds).
BUILDING, CAR, POLE, TRUNK, CANOPY, FLAT = range(6)  # FLAT: unlit, unfogged (geometry tests)


# ---------------------------------------------------------------------------------------------
# Styles: the look of the world (held-out looks check that a model is not tuned to one look).

RGB = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class Style:
  """Look parameters of a world: palettes, texture scales, densities and road markings.

  The defaults are the `default` look. A style changes neither the road grid nor the
  trajectories (same poses for the same seed). Caches record the style by name only: a changed
  look needs a new name (or a `GENERATOR_VERSION` bump, which invalidates every cache).
  """

  name: str = "default"
  # Ground palette and texture. The texture scales multiply the texel sizes (> 1: coarser), the
  # contrasts the texture amplitudes.
  asphalt: RGB = (82, 82, 86)
  sidewalk: RGB = (150, 146, 139)
  kerb: RGB = (178, 175, 168)
  grass: RGB = (68, 96, 44)  # yard shades run from grass to dirt with the mid-scale texture
  dirt: RGB = (118, 104, 78)
  ground_texture_scale: float = 1.0
  asphalt_contrast: float = 1.0
  # Road markings: centre line "dashed" (3 m on, 6 m off), "solid" or "none"; edge lines; stop
  # lines and zebra crossings at intersections.
  centre_line: str = "dashed"
  edge_lines: bool = True
  crossings: bool = True
  marking: RGB = (222, 222, 214)
  centre_marking: RGB = (222, 222, 214)
  # Sky (horizon, also the fog colour, and zenith).
  sky_horizon: RGB = (205, 212, 220)
  sky_zenith: RGB = (95, 140, 210)
  # Buildings: facade hues (times a tone), sizes (m), gaps, setbacks, heights
  # clip(gamma(4, 3) x district factor), window glass, facade texture.
  facade_colors: tuple[RGB, ...] = ((200, 185, 160), (180, 90, 70), (210, 205, 195),
                                    (150, 150, 155), (225, 210, 170), (120, 110, 100))
  facade_tone: tuple[float, float] = (0.55, 1.0)
  park_fraction: float = 0.12  # blocks without buildings (more trees)
  building_width: tuple[float, float] = (8.0, 30.0)
  building_depth: tuple[float, float] = (8.0, 18.0)
  no_gap_fraction: float = 0.35  # buildings that touch their neighbour
  gap: tuple[float, float] = (1.0, 8.0)
  setback_fraction: float = 0.6  # the others stand 0.3 m behind the sidewalk
  setback: tuple[float, float] = (0.5, 6.0)
  district_height: tuple[float, float] = (0.7, 1.5)
  height: tuple[float, float] = (4.0, 32.0)
  shop_fraction: float = 0.4
  glass: RGB = (48, 58, 70)
  facade_texture_scale: float = 1.0
  facade_contrast: float = 1.0
  # Trees (trees per yard / park block, street trees: chance to start / continue a row and
  # spacing), poles (spacing), parked cars (chance per free slot).
  yard_trees: tuple[int, int] = (0, 5)  # rng.integers range (high exclusive)
  park_trees: tuple[int, int] = (6, 14)
  street_tree_chance: float = 0.6
  street_tree_spacing: tuple[float, float] = (12.0, 30.0)
  trunk: RGB = (95, 75, 55)
  foliage: RGB = (60, 100, 45)
  pole_spacing: tuple[float, float] = (25.0, 45.0)
  pole: RGB = (125, 125, 128)
  parked_car_chance: float = 0.55

  def __post_init__(self):
    if self.centre_line not in ("dashed", "solid", "none"):
      raise ValueError(f"style {self.name!r}: centre_line must be dashed, solid or none, got "
                       f"{self.centre_line!r}")


_DEFAULT_STYLE = Style()
STYLES = {s.name: s for s in (
    _DEFAULT_STYLE,
    # Sparse low houses with front yards, many trees, no centre or edge lines, warm/green
    # palette, coarser asphalt.
    dataclasses.replace(
        _DEFAULT_STYLE, name="suburb", asphalt=(96, 92, 86), sidewalk=(172, 162, 142),
        kerb=(190, 182, 165), grass=(62, 118, 38), dirt=(112, 112, 58),
        ground_texture_scale=1.8, asphalt_contrast=1.25, centre_line="none", edge_lines=False,
        sky_horizon=(226, 218, 198), sky_zenith=(105, 155, 205),
        facade_colors=((232, 216, 182), (205, 150, 112), (172, 192, 158), (238, 228, 212),
                       (188, 122, 92), (214, 196, 140)),
        facade_tone=(0.75, 1.0), park_fraction=0.3, building_width=(8.0, 15.0),
        building_depth=(8.0, 12.0), no_gap_fraction=0.05, gap=(6.0, 18.0), setback_fraction=0.9,
        setback=(4.0, 9.0), district_height=(0.3, 0.55), height=(3.5, 9.0), shop_fraction=0.05,
        facade_texture_scale=1.5, yard_trees=(6, 14), park_trees=(12, 24), street_tree_chance=0.9,
        street_tree_spacing=(8.0, 16.0), foliage=(52, 112, 40), pole_spacing=(40.0, 70.0),
        parked_car_chance=0.3),
    # Dense large grey/blue halls and blocks, few trees, yellow solid centre line, finer and
    # higher-contrast facade texture, finer asphalt.
    dataclasses.replace(
        _DEFAULT_STYLE, name="industrial", asphalt=(70, 74, 80), sidewalk=(132, 136, 142),
        kerb=(158, 161, 166), grass=(78, 88, 62), dirt=(104, 100, 92), ground_texture_scale=0.6,
        asphalt_contrast=0.85, centre_line="solid", marking=(214, 218, 222),
        centre_marking=(228, 184, 40), sky_horizon=(188, 196, 208), sky_zenith=(118, 138, 170),
        facade_colors=((140, 150, 166), (110, 120, 136), (172, 176, 182), (90, 100, 116),
                       (158, 160, 152), (120, 132, 152)),
        facade_tone=(0.7, 1.0), park_fraction=0.03, building_width=(20.0, 45.0),
        building_depth=(14.0, 26.0), no_gap_fraction=0.7, gap=(1.0, 4.0),
        district_height=(1.0, 1.8), height=(6.0, 40.0), shop_fraction=0.1, glass=(62, 78, 98),
        facade_texture_scale=0.5, facade_contrast=1.5, yard_trees=(0, 2), park_trees=(2, 5),
        street_tree_chance=0.15, pole_spacing=(15.0, 25.0), pole=(150, 150, 140),
        parked_car_chance=0.7),
)}


def get_style(style: "str | Style") -> Style:
  """The preset named `style` (a `Style` passes through); ValueError listing the known names."""
  if isinstance(style, Style):
    return style
  if style not in STYLES:
    raise ValueError(f"unknown synthetic style {style!r}; known: {sorted(STYLES)}")
  return STYLES[style]


# ---------------------------------------------------------------------------------------------
# Textures.


def _pink_noise(rng: np.random.Generator, size: int, exponent: float, low_cut: float = 1.0
                ) -> np.ndarray:
  """f32[size, size] tileable noise with amplitude spectrum ~ f^-exponent, zero mean, unit std."""
  fy = np.fft.fftfreq(size)[:, None] * size
  fx = np.fft.rfftfreq(size)[None, :] * size
  f = np.sqrt(fx * fx + fy * fy)
  amp = np.where(f >= low_cut, np.maximum(f, 1.0) ** -exponent, 0.0)
  spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
  out = np.fft.irfft2(spec, s=(size, size)).astype(np.float32)
  return (out - out.mean()) / (out.std() + 1e-8)


def _blobs(rng: np.random.Generator, size: int, count: int, radius: tuple[float, float],
           blur: bool = True) -> np.ndarray:
  """f32[size, size] tileable field of (soft) discs with random signs (stains, stones)."""
  canvas = np.zeros((3 * size, 3 * size), np.float32)
  for _ in range(count):
    x, y = rng.uniform(0, size, 2)
    r = rng.uniform(*radius)
    value = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0))
    for ox in (0, size, 2 * size):  # draw in all 9 copies so the centre tile wraps
      for oy in (0, size, 2 * size):
        cv2.circle(canvas, (int(x + ox), int(y + oy)), int(r), value, -1, lineType=cv2.LINE_AA)
  if blur:
    canvas = cv2.GaussianBlur(canvas, (0, 0), max(1.0, radius[0] * 0.3))
  return canvas[size:2 * size, size:2 * size].copy()


def _tiled_draw(size: int, draw) -> np.ndarray:
  """Calls draw(canvas, offset) for the 9 copies of a 3x3 canvas; returns the wrapped centre."""
  canvas = np.zeros((3 * size, 3 * size), np.float32)
  for ox in (0, size, 2 * size):
    for oy in (0, size, 2 * size):
      draw(canvas, np.array([ox, oy]))
  return canvas[size:2 * size, size:2 * size].copy()


def _cracks(rng: np.random.Generator, size: int, count: int, value: float) -> np.ndarray:
  """f32[size, size] tileable thin dark random-walk polylines (cracks, tar seams)."""
  lines = []
  for _ in range(count):
    steps = int(rng.integers(8, 40))
    heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.35, steps))
    pts = rng.uniform(0, size, 2) + np.cumsum(rng.uniform(3, 9, (steps, 1)) *
                                              np.stack([np.cos(heading), np.sin(heading)], 1), 0)
    lines.append((pts, int(rng.integers(1, 3)), value * rng.uniform(0.6, 1.0)))

  def draw(canvas, off):
    for pts, width, v in lines:
      cv2.polylines(canvas, [(pts + off).astype(np.int32)], False, float(v), width, cv2.LINE_AA)

  return _tiled_draw(size, draw)


def _patches(rng: np.random.Generator, size: int, count: int, extent: tuple[float, float],
             amp: float) -> np.ndarray:
  """f32[size, size] tileable sharp-edged rectangles of +-amp (asphalt repairs, slabs)."""
  rects = [(rng.uniform(0, size, 2), rng.uniform(*extent, 2), amp * rng.uniform(-1, 1))
           for _ in range(count)]

  def draw(canvas, off):
    for corner, ext, v in rects:
      p0 = (corner + off).astype(np.int32)
      cv2.rectangle(canvas, tuple(int(c) for c in p0), tuple(int(c) for c in p0 + ext.astype(int)),
                    float(v), -1)

  return _tiled_draw(size, draw)


def _mip_pyramid(tex: np.ndarray, levels: int) -> list[np.ndarray]:
  """Box-filtered (periodic) mip levels, each padded by one wrapped row/column for remap."""
  out = []
  level = tex.astype(np.float32)
  for _ in range(levels):
    out.append(np.pad(level, ((0, 1), (0, 1)), mode="wrap"))
    if level.shape[0] < 4:
      break
    h, w = level.shape
    level = level.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
  return out


@dataclasses.dataclass
class _Tile:
  """A periodic texture with mip levels, sampled at world coordinates (metres)."""

  levels: list[np.ndarray]
  texel_m: float
  angle: float  # rotation of the tile against the world axes (hides the grid alignment)

  @property
  def size(self) -> int:
    return self.levels[0].shape[0] - 1

  def sample(self, dx: np.ndarray, dy: np.ndarray, level: int,
             origin: tuple[float, float] = (0.0, 0.0), rotate: bool = True) -> np.ndarray:
    """f32[n] bilinear samples at world points ``origin + (dx, dy)`` (metres).

    `dx`, `dy` are f32 offsets from `origin` (f64): the periodic phase of the origin is taken in
    f64 so that texture coordinates stay precise kilometres away from the city origin.
    """
    level = int(min(max(level, 0), len(self.levels) - 1))
    angle = self.angle if rotate else 0.0
    c, s = math.cos(angle), math.sin(angle)
    scale = 1.0 / (self.texel_m * 2 ** level)
    n = float(self.size >> level)
    u0 = ((c * origin[0] + s * origin[1]) * scale) % n
    v0 = ((-s * origin[0] + c * origin[1]) * scale) % n
    count = dx.size
    if count == 0:
      return np.zeros(0, np.float32)
    cols = 1024
    rows = -(-count // cols)
    maps = np.zeros((2, rows * cols), np.float32)
    u, v = maps[0, :count], maps[1, :count]
    np.multiply(dx, np.float32(c * scale), out=u)
    np.multiply(dy, np.float32(c * scale), out=v)
    if s != 0.0:
      u += dy * np.float32(s * scale)
      v -= dx * np.float32(s * scale)
    u += np.float32(u0)
    v += np.float32(v0)
    # Wrap into [0, n] (np.mod is ~6x slower on f32); index n is the padded wrap column.
    u -= np.floor(u * np.float32(1.0 / n)) * np.float32(n)
    v -= np.floor(v * np.float32(1.0 / n)) * np.float32(n)
    out = cv2.remap(self.levels[level], maps[0].reshape(rows, cols), maps[1].reshape(rows, cols),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:count]


# ---------------------------------------------------------------------------------------------
# The world.


@dataclasses.dataclass
class Boxes:
  """Axis-aligned boxes in the city frame; every field has the box count B as first axis."""

  lo: np.ndarray  # f64[B, 3]
  hi: np.ndarray  # f64[B, 3]
  kind: np.ndarray  # i32[B] material (BUILDING, CAR, ...)
  color: np.ndarray  # f32[B, 3] base RGB 0-255
  param: np.ndarray  # f32[B, 4] per-kind parameters (windows: spacing, width, floor height, shop)

  @staticmethod
  def empty() -> "Boxes":
    return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int32),
                 np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32))

  @staticmethod
  def concat(parts: list["Boxes"]) -> "Boxes":
    parts = [p for p in parts if len(p.kind)] or [Boxes.empty()]
    return Boxes(*(np.concatenate([getattr(p, f.name) for p in parts])
                   for f in dataclasses.fields(Boxes)))

  def __len__(self) -> int:
    return len(self.kind)


def make_box(lo, hi, kind: int, color, param=(0.0, 0.0, 0.0, 0.0)) -> Boxes:
  """One box (for scene additions, e.g. in tests)."""
  return Boxes(np.array([lo], np.float64), np.array([hi], np.float64), np.array([kind], np.int32),
               np.array([color], np.float32), np.array([param], np.float32))


class World:
  """The seeded city: road grid, ground textures, lazily generated block contents.

  `style` (a `STYLES` name or a `Style`) sets the look; the road grid depends on the seed alone.
  """

  def __init__(self, seed: int = 0, style: "str | Style" = "default"):
    self.seed = int(seed)
    self.style = get_style(style)
    rng = np.random.default_rng([self.seed, 7001])
    self.road_x = np.cumsum(np.concatenate([[0.0], rng.uniform(*ROAD_SPACING_M, NUM_ROADS[0] - 1)]))
    self.road_y = np.cumsum(np.concatenate([[0.0], rng.uniform(*ROAD_SPACING_M, NUM_ROADS[1] - 1)]))
    # Beyond the mapped grid the same spacing rule continues (the view reaches past the regions).
    ext = rng.uniform(*ROAD_SPACING_M, 8)
    self.road_x = np.concatenate([self.road_x[0] - np.cumsum(ext[:4])[::-1], self.road_x,
                                  self.road_x[-1] + np.cumsum(ext[4:])])
    ext = rng.uniform(*ROAD_SPACING_M, 8)
    self.road_y = np.concatenate([self.road_y[0] - np.cumsum(ext[:4])[::-1], self.road_y,
                                  self.road_y[-1] + np.cumsum(ext[4:])])
    self.grid_offset = 4  # road index i of the region tables = road_x[i + grid_offset]
    self.sun = np.array([0.45, -0.55, 0.70], np.float32)
    self.sun /= np.linalg.norm(self.sun)
    self._blocks: dict[tuple[int, int], Boxes] = {}
    self._near_key = None
    self._near_boxes = Boxes.empty()
    self.extra = Boxes.empty()  # boxes added by the caller (tests)
    self._tiles = None
    self._tables: dict[int, tuple[float, np.ndarray]] = {}

  def _textures(self) -> tuple[_Tile, _Tile, _Tile]:
    """The ground/facade noise tiles (built on first use: trajectories do not need them)."""
    if self._tiles is None:
      rng = np.random.default_rng([self.seed, 7002])
      self._tiles = self._make_tiles(rng)
      # The style rescales the ground and facade textures by their texel sizes (the same noise
      # arrays); clouds and foliage keep the unscaled tiles.
      g, f = self.style.ground_texture_scale, self.style.facade_texture_scale
      self._ground_tiles = tuple(dataclasses.replace(t, texel_m=t.texel_m * g) for t in self._tiles)
      self._facade_tile = dataclasses.replace(self._tiles[1], texel_m=self._tiles[1].texel_m * f)
    return self._tiles

  fine = property(lambda self: self._textures()[0])
  mid = property(lambda self: self._textures()[1])
  coarse = property(lambda self: self._textures()[2])

  @property
  def ground_tiles(self) -> tuple[_Tile, _Tile, _Tile]:
    """(fine, mid, coarse) tiles of the ground, scaled by the style."""
    self._textures()
    return self._ground_tiles

  @property
  def facade_tile(self) -> _Tile:
    """The 16 cm tile scaled by the style, for facades and other box faces."""
    self._textures()
    return self._facade_tile

  @staticmethod
  def _make_tiles(rng: np.random.Generator) -> tuple[_Tile, _Tile, _Tile]:
    # 2 cm texels (20 m period): grain, aggregate stones, stains, cracks.
    fine = (0.8 * _pink_noise(rng, 1024, 0.9)
            + 0.7 * np.sign(rng.standard_normal((1024, 1024))) * (rng.random((1024, 1024)) < 0.06)
            + 0.9 * _blobs(rng, 1024, 2500, (1, 3), blur=False)
            + 0.5 * _blobs(rng, 1024, 120, (3, 14))
            + _cracks(rng, 1024, 40, -2.0))
    # 16 cm texels (164 m period): large-scale noise, stains, repair patches with sharp edges.
    mid = (_pink_noise(rng, 1024, 1.1) + 1.2 * _blobs(rng, 1024, 160, (3, 25))
           + _patches(rng, 1024, 90, (5, 30), 0.9) + _cracks(rng, 1024, 25, -1.5))
    fine = _Tile(_mip_pyramid(fine, 10), texel_m=0.02, angle=0.3)
    mid = _Tile(_mip_pyramid(mid, 8), texel_m=0.16, angle=-0.55)
    coarse = _Tile(_mip_pyramid(_pink_noise(rng, 512, 1.3), 4), texel_m=1.6, angle=0.9)
    return fine, mid, coarse

  # Road-grid geometry --------------------------------------------------------------------------
  def node_xy(self, i: int, j: int) -> np.ndarray:
    """City-frame position of intersection (i, j) in region-table road indices."""
    return np.array([self.road_x[i + self.grid_offset], self.road_y[j + self.grid_offset]])

  @staticmethod
  def _nearest_line(coord: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """Signed offset of each coordinate from the nearest grid line."""
    k = np.clip(np.searchsorted(lines, coord), 1, len(lines) - 1)
    lo, hi = lines[k - 1], lines[k]
    return np.where(coord - lo < hi - coord, coord - lo, coord - hi)

  def road_offsets(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(dx to the nearest north-south road, dy to the nearest east-west road)."""
    return self._nearest_line(x, self.road_x), self._nearest_line(y, self.road_y)

  _LINE_TABLE_M = 0.5

  def _line_table(self, lines: np.ndarray) -> tuple[float, np.ndarray]:
    """(start, f64[K]) the nearest road line of every 0.5 m cell, 600 m beyond the grid."""
    start = float(lines[0]) - 600.0
    cells = start + (np.arange(int((lines[-1] + 600.0 - start) / self._LINE_TABLE_M) + 1) + 0.5) * \
        self._LINE_TABLE_M
    return start, lines[np.clip(np.round(np.interp(cells, lines, np.arange(len(lines)))), 0,
                                len(lines) - 1).astype(int)]

  def road_offsets_rel(self, d: np.ndarray, origin: float, axis: int) -> np.ndarray:
    """f32 |offset| from the nearest road line of world coordinate ``origin + d`` along `axis`.

    A table lookup (~3x faster than searchsorted); inside a table cell the nearest line can only
    be wrong within 0.25 m of the mid-line between two roads, far from any kerb.
    """
    if axis not in self._tables:
      self._tables[axis] = self._line_table(self.road_x if axis == 0 else self.road_y)
    start, table = self._tables[axis]
    rel = (table - origin).astype(np.float32)
    k = ((d + np.float32(origin - start)) * np.float32(1.0 / self._LINE_TABLE_M)).astype(np.int32)
    np.clip(k, 0, len(table) - 1, out=k)
    return np.abs(d - np.take(rel, k))

  # Block contents ------------------------------------------------------------------------------
  def block(self, bi: int, bj: int) -> Boxes:
    """Boxes of the block between roads bi, bi+1 (x) and bj, bj+1 (y), raw road-array indices."""
    key = (bi, bj)
    if key not in self._blocks:
      self._blocks[key] = self._make_block(bi, bj)
    return self._blocks[key]

  def _make_block(self, bi: int, bj: int) -> Boxes:
    rng = np.random.default_rng([self.seed, 9103, bi, bj])
    x0, x1 = self.road_x[bi] + BLOCK_INSET_M, self.road_x[bi + 1] - BLOCK_INSET_M
    y0, y1 = self.road_y[bj] + BLOCK_INSET_M, self.road_y[bj + 1] - BLOCK_INSET_M
    lo, hi, kind, color, param = [], [], [], [], []

    def add(l, h, k, c, p=(0.0, 0.0, 0.0, 0.0)):
      lo.append(l), hi.append(h), kind.append(k), color.append(c), param.append(p)

    # Every draw below takes its range from the style, in the same order whatever the style.
    st = self.style
    park = rng.random() < st.park_fraction
    district_height = rng.uniform(*st.district_height)
    # Buildings along the four sides, facing the roads; sides in (axis, side sign) order.
    if not park:
      for side in range(4):
        along_x = side < 2  # the south (0) and north (1) sides run along x
        a0, a1 = (x0, x1) if along_x else (y0, y1)
        if not along_x:  # leave the corners to the x-running rows
          a0, a1 = a0 + 14.0, a1 - 14.0
        pos = a0 + rng.uniform(0, 4)
        while pos < a1 - 6:
          width = min(rng.uniform(*st.building_width), a1 - pos)
          depth = rng.uniform(*st.building_depth)
          setback = rng.uniform(*st.setback) if rng.random() < st.setback_fraction else 0.3
          height = float(np.clip(rng.gamma(4.0, 3.0) * district_height, *st.height))
          if along_x:
            ylo = y0 + setback if side == 0 else y1 - setback - depth
            l, h = (pos, ylo, 0.0), (pos + width, ylo + depth, height)
          else:
            xlo = x0 + setback if side == 2 else x1 - setback - depth
            l, h = (xlo, pos, 0.0), (xlo + depth, pos + width, height)
          tone = rng.uniform(*st.facade_tone)
          hue = rng.choice(st.facade_colors)
          spacing = rng.uniform(2.4, 4.0)
          add(l, h, BUILDING, tuple(float(c) * tone for c in hue),
              (spacing, spacing * rng.uniform(0.35, 0.65), rng.uniform(2.8, 3.6),
               float(rng.random() < st.shop_fraction)))
          pos += width + (0.0 if rng.random() < st.no_gap_fraction else rng.uniform(*st.gap))
    # Trees in the yards / parks, poles and parked cars along each adjacent road.
    n_trees = int(rng.integers(*st.park_trees) if park else rng.integers(*st.yard_trees))
    for _ in range(n_trees):
      tx, ty = rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2)
      if not park:  # yards: just inside the block edge
        if rng.random() < 0.5:
          ty = y0 + rng.uniform(0.5, 2.5) if rng.random() < 0.5 else y1 - rng.uniform(0.5, 2.5)
        else:
          tx = x0 + rng.uniform(0.5, 2.5) if rng.random() < 0.5 else x1 - rng.uniform(0.5, 2.5)
      self._add_tree(add, rng, tx, ty)
    for side in range(4):
      along_x = side < 2
      road_c = (self.road_y[bj] if side == 0 else self.road_y[bj + 1]) if along_x else \
               (self.road_x[bi] if side == 2 else self.road_x[bi + 1])
      sgn = 1.0 if side in (0, 2) else -1.0  # from the road centre towards the block
      a0 = (self.road_x[bi] if along_x else self.road_y[bj]) + ROAD_HALF_M + 10.0
      a1 = (self.road_x[bi + 1] if along_x else self.road_y[bj + 1]) - ROAD_HALF_M - 10.0
      # Poles at the kerb.
      pos = a0 + rng.uniform(0, 20)
      while pos < a1:
        c = road_c + sgn * (ROAD_HALF_M + 0.6)
        self._add_upright(add, along_x, pos, c, 0.22, 0.22, rng.uniform(5.0, 8.0), POLE,
                          st.pole)
        pos += rng.uniform(*st.pole_spacing)
      # Street trees on the sidewalk.
      pos = a0 + rng.uniform(0, 15)
      while pos < a1 and rng.random() < st.street_tree_chance:
        c = road_c + sgn * (ROAD_HALF_M + 2.2)
        tx, ty = (pos, c) if along_x else (c, pos)
        self._add_tree(add, rng, tx, ty)
        pos += rng.uniform(*st.street_tree_spacing)
      # Parked cars in the parking strip (kerb side of the lane edge).
      pos = a0 + rng.uniform(0, 8)
      while pos < a1 - 5:
        if rng.random() < st.parked_car_chance:
          length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95)
          body_h, height = rng.uniform(0.85, 1.0), rng.uniform(1.4, 1.7)
          c = road_c + sgn * (LANE_EDGE_M + 0.25 + width / 2)
          hue = rng.choice([(190, 30, 30), (30, 60, 150), (220, 220, 225), (35, 35, 38),
                            (150, 155, 160), (200, 170, 40), (40, 110, 60)])
          car_color = tuple(float(v) * rng.uniform(0.8, 1.05) for v in hue)
          centre_pos = pos + length / 2
          self._add_upright(add, along_x, centre_pos, c, length, width, body_h, CAR, car_color)
          cabin = length * rng.uniform(0.5, 0.62)  # param[0] = 1: the glazed cabin
          self._add_upright(add, along_x, centre_pos - rng.choice([-1, 1]) * 0.05 * length, c,
                            cabin, width * 0.88, height, CAR, car_color, z0=body_h,
                            param=(1.0, 0.0, 0.0, 0.0))
          pos += length + rng.uniform(0.8, 3.0)
        else:
          pos += rng.uniform(5, 20)
    if not kind:
      return Boxes.empty()
    return Boxes(np.array(lo, np.float64), np.array(hi, np.float64), np.array(kind, np.int32),
                 np.array(color, np.float32), np.array(param, np.float32))

  @staticmethod
  def _add_upright(add, along_x, pos, c, length, width, height, kind, color, z0=0.0,
                   param=(0.0, 0.0, 0.0, 0.0)):
    """A box centred at `pos` along the road axis and `c` across it, from z0 to height."""
    if along_x:
      add((pos - length / 2, c - width / 2, z0), (pos + length / 2, c + width / 2, height), kind,
          color, param)
    else:
      add((c - width / 2, pos - length / 2, z0), (c + width / 2, pos + length / 2, height), kind,
          color, param)

  def _add_tree(self, add, rng, tx, ty):
    trunk_h = rng.uniform(2.2, 3.2)
    r = rng.uniform(0.12, 0.2)
    add((tx - r, ty - r, 0.0), (tx + r, ty + r, trunk_h), TRUNK, self.style.trunk)
    w = rng.uniform(1.2, 2.2)
    add((tx - w, ty - w, trunk_h - 0.3), (tx + w, ty + w, trunk_h + rng.uniform(2.0, 4.0)), CANOPY,
        tuple(float(v) * rng.uniform(0.75, 1.1) for v in self.style.foliage))

  def boxes_near(self, xy: np.ndarray, radius: float) -> Boxes:
    """Boxes of every block touching the square of half-size `radius` around `xy` (+ extras)."""
    i0 = max(int(np.searchsorted(self.road_x, xy[0] - radius)) - 1, 0)
    i1 = min(int(np.searchsorted(self.road_x, xy[0] + radius)), len(self.road_x) - 1)
    j0 = max(int(np.searchsorted(self.road_y, xy[1] - radius)) - 1, 0)
    j1 = min(int(np.searchsorted(self.road_y, xy[1] + radius)), len(self.road_y) - 1)
    key = (i0, i1, j0, j1, id(self.extra))
    if key != self._near_key:
      self._near_boxes = Boxes.concat([self.block(bi, bj) for bi in range(i0, i1)
                                       for bj in range(j0, j1)] + [self.extra])
      self._near_key = key
    return self._near_boxes


# ---------------------------------------------------------------------------------------------
# Renderer.

# Palette indices of the ground materials (asphalt, sidewalk, kerb, markings, 8 yard shades from
# grass to dirt), then of the parts that replace a box's own colour (glass, sills, car glass,
# wheels), then of the boxes' own colours.
_YARD_SHADES = 8
ASPHALT, SIDEWALK, KERB, MARKING, CENTRE_MARKING, YARD = range(6)
GLASS, SILL, CAR_GLASS, WHEEL = range(YARD + _YARD_SHADES, YARD + _YARD_SHADES + 4)
_BOX_COLOR0 = WHEEL + 1  # palette index of box 0's own colour


def _palette(style: Style) -> np.ndarray:
  """f32[_BOX_COLOR0, 3] the palette entries before the boxes' own colours."""
  shade = (np.arange(_YARD_SHADES, dtype=np.float32) / (_YARD_SHADES - 1))[:, None]
  grass = np.array(style.grass, np.float32)
  return np.concatenate([
      np.array([style.asphalt, style.sidewalk, style.kerb, style.marking, style.centre_marking],
               np.float32),
      grass + (np.array(style.dirt, np.float32) - grass) * shade,
      np.array([style.glass, (210, 205, 195), (30, 34, 40), (22, 22, 22)], np.float32)])


_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                       [0, 4], [1, 5], [2, 6], [3, 7]])
_CORNER_BITS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.float64)


class Renderer:
  """Renders the world from a camera pose; fixed intrinsics and image size.

  Every ground or box pixel gets a palette index and a scalar (texture x shading x fog
  transmittance); the colour is composed once for the whole image, the sky is drawn on top.
  """

  def __init__(self, world: World, K: np.ndarray, image_size: tuple[int, int]):
    self.world = world
    self.K = np.asarray(K, np.float64)
    self.width, self.height = int(image_size[0]), int(image_size[1])
    w, h = self.width, self.height
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    # Camera-frame rays with z = 1 (pixel centres at integer coordinates), so the ray parameter
    # is the z-depth.
    d = np.stack([u.ravel(), v.ravel(), np.ones(w * h)], 0)
    rays = np.linalg.solve(self.K, d)
    self.ray_x = rays[0].astype(np.float32)  # [H*W]
    self.ray_y = rays[1].astype(np.float32)
    self.ray_norm = np.linalg.norm(rays, axis=0).astype(np.float32)  # range per unit z-depth
    # Pixel angular size (rad) for the mip footprint.
    self.pixel_angle = (1.0 / self.K[0, 0] / self.ray_norm).astype(np.float32)
    r2 = ((u - self.K[0, 2]) ** 2 + (v - self.K[1, 2]) ** 2) / (self.K[0, 0] ** 2)
    self.vignette = (1.0 / (1.0 + 0.35 * r2) ** 2).astype(np.float32)[..., None]  # [H, W, 1]
    noise_rng = np.random.default_rng([world.seed, 313])
    self.noise = noise_rng.normal(0.0, 1.6, (h + 64, w + 64, 3)).astype(np.float32)
    self.blur_sigma = 0.6 * max(w / IMAGE_SIZE[0], 0.25)
    self.palette = _palette(world.style)
    self.sky_horizon = np.array(world.style.sky_horizon, np.float32)
    self.sky_zenith = np.array(world.style.sky_zenith, np.float32)

  # -----------------------------------------------------------------------------------------
  def render(self, cam_to_world: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Linear RGB and buffers for one camera pose.

    Args:
      cam_to_world: f64[4, 4] camera (x right, y down, z forward) -> city frame.
    Returns:
      rgb f32[H, W, 3] (0-255, before exposure/noise) and aux: depth f32[H, W] (z-depth, inf for
      sky), obj i32[H, W] (index into aux["boxes"], -1 ground/sky), boxes (the candidate Boxes).
    """
    w, h = self.width, self.height
    rot = np.asarray(cam_to_world[:3, :3], np.float64)
    centre = np.asarray(cam_to_world[:3, 3], np.float64)
    r32 = rot.astype(np.float32)
    # City-frame ray directions (z-depth units): rot @ (x, y, 1) per pixel.
    rays = np.empty((3, w * h), np.float32)
    for a in range(3):
      np.multiply(self.ray_x, r32[a, 0], out=rays[a])
      rays[a] += self.ray_y * r32[a, 1]
      rays[a] += r32[a, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
      inv = np.float32(1.0) / rays
      t_ground = np.where(rays[2] < -1e-6, np.float32(-centre[2]) * inv[2], np.float32(np.inf))
    t_ground[t_ground * self.ray_norm > GROUND_FAR_M] = np.inf
    depth = t_ground.reshape(h, w)
    obj = np.full((h, w), -1, np.int32)

    boxes = self.world.boxes_near(centre[:2], CULL_BUILDING_M)
    order, rects, zmin = self._visible_boxes(boxes, rot, centre)
    lo_rel = (boxes.lo - centre).astype(np.float32)  # [B, 3] box bounds relative to the camera
    hi_rel = (boxes.hi - centre).astype(np.float32)
    entry_axis = np.zeros((h, w), np.int8)  # axis of the face each box pixel is seen through
    inv3 = inv.reshape(3, h, w)
    for b in order:
      r0, r1, c0, c1 = rects[b]
      dreg = depth[r0:r1, c0:c1]
      if dreg.max() <= zmin[b]:
        continue  # everything in its rectangle is already nearer
      ia = inv3[:, r0:r1, c0:c1]  # [3, h', w'] slab test
      ta = lo_rel[b][:, None, None] * ia
      tb = hi_rel[b][:, None, None] * ia
      t_in = np.minimum(ta, tb)  # slab entries per axis; the ray enters the box at their max
      in01 = np.maximum(t_in[0], t_in[1])
      t_near = np.maximum(in01, t_in[2])
      t_far = np.maximum(ta, tb).min(axis=0)
      hit = (t_near <= t_far) & (t_near > NEAR_M) & (t_near < dreg)
      np.copyto(dreg, t_near, where=hit)
      np.copyto(obj[r0:r1, c0:c1], b, where=hit)
      axis = np.where(t_in[2] > in01, np.int8(2), (t_in[1] > t_in[0]).view(np.int8))
      np.copyto(entry_axis[r0:r1, c0:c1], axis, where=hit)

    depth_f, obj_f = depth.reshape(-1), obj.reshape(-1)
    finite = depth_f < np.inf
    sky = np.flatnonzero(~finite)
    ground = np.flatnonzero(finite & (obj_f < 0))
    solid = np.flatnonzero(obj_f >= 0)
    src = np.zeros(w * h, np.int32)  # palette index per pixel
    scale = np.zeros(w * h, np.float32)  # texture x shading, later x fog transmittance
    src[ground], scale[ground] = self._shade_ground(rays[:, ground], depth_f[ground], centre,
                                                    ground)
    unfogged = None
    if solid.size:
      src[solid], scale[solid], unfogged = self._shade_boxes(
          boxes, lo_rel, hi_rel, obj_f[solid], entry_axis.reshape(-1)[solid], rays[:, solid],
          depth_f[solid], centre)
      unfogged = solid[unfogged]
    # Distance fog into the horizon colour (the sky gets its own colour below).
    trans = np.exp(np.where(finite, depth_f, np.float32(0.0)) * self.ray_norm *
                   np.float32(-1.0 / FOG_M))
    if unfogged is not None and unfogged.size:
      trans[unfogged] = 1.0
    scale *= trans
    # Compose per colour plane (1-D ops; numpy is slow on [N, 3] broadcasts), sky on top.
    palette = np.ascontiguousarray(
        np.concatenate([self.palette, boxes.color]).astype(np.float32).T)
    fog = np.float32(1.0) - trans
    planes = np.empty((3, w * h), np.float32)
    for c in range(3):
      np.take(palette[c], src, out=planes[c])
      planes[c] *= scale
      planes[c] += self.sky_horizon[c] * fog
    if sky.size:
      planes[:, sky] = self._shade_sky(rays[:, sky], centre)
    out = cv2.merge([planes[c].reshape(h, w) for c in range(3)])
    return out, {"depth": depth, "obj": obj, "boxes": boxes}

  def _visible_boxes(self, boxes: Boxes, rot: np.ndarray, centre: np.ndarray):
    """Boxes inside the cull radius whose near-clipped projection meets the image.

    Returns (order front to back, rects i64[B, 4] (r0, r1, c0, c1), zmin f64[B] nearest z-depth).
    """
    nb = len(boxes)
    if nb == 0:
      return np.zeros(0, np.int64), np.zeros((0, 4), np.int64), np.zeros(0)
    # Distance from the camera to the box (0 inside), per kind cull radius.
    gap = np.maximum(np.maximum(boxes.lo - centre, centre - boxes.hi), 0.0)
    dist = np.linalg.norm(gap, axis=1)
    radius = np.where(boxes.kind == BUILDING, CULL_BUILDING_M,
                      np.where(boxes.kind == FLAT, np.inf, CULL_SMALL_M))
    corners = boxes.lo[:, None, :] + _CORNER_BITS[None] * (boxes.hi - boxes.lo)[:, None, :]  # [B, 8, 3]
    cam = (corners - centre) @ rot  # [B, 8, 3] camera frame (rot^T applied to rows)
    za, zb = cam[:, _BOX_EDGES[:, 0], 2], cam[:, _BOX_EDGES[:, 1], 2]  # [B, 12]
    crosses = (za - NEAR_M) * (zb - NEAR_M) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
      f = np.where(crosses, (NEAR_M - za) / (zb - za), 0.0)[..., None]
    cut = cam[:, _BOX_EDGES[:, 0]] + f * (cam[:, _BOX_EDGES[:, 1]] - cam[:, _BOX_EDGES[:, 0]])
    pts = np.concatenate([cam, cut], axis=1)  # [B, 20, 3]
    valid = np.concatenate([cam[..., 2] >= NEAR_M, crosses], axis=1)  # [B, 20]
    z = np.where(valid, np.maximum(pts[..., 2], NEAR_M), 1.0)
    u = self.K[0, 0] * pts[..., 0] / z + self.K[0, 1] * pts[..., 1] / z + self.K[0, 2]
    v = self.K[1, 1] * pts[..., 1] / z + self.K[1, 2]
    umin = np.where(valid, u, np.inf).min(1)
    umax = np.where(valid, u, -np.inf).max(1)
    vmin = np.where(valid, v, np.inf).min(1)
    vmax = np.where(valid, v, -np.inf).max(1)
    zmin = np.where(valid, pts[..., 2], np.inf).min(1)
    # Pixel centres sit at integer coordinates; one pixel of slack, clipped to the image.
    with np.errstate(invalid="ignore"):
      c0 = np.clip(np.floor(umin), 0, self.width).astype(np.int64)
      c1 = np.clip(np.ceil(umax) + 1, 0, self.width).astype(np.int64)
      r0 = np.clip(np.floor(vmin), 0, self.height).astype(np.int64)
      r1 = np.clip(np.ceil(vmax) + 1, 0, self.height).astype(np.int64)
    keep = valid.any(1) & (dist < radius) & (c1 > c0) & (r1 > r0)
    order = np.flatnonzero(keep)
    order = order[np.argsort(zmin[order], kind="stable")]
    rects = np.stack([r0, r1, c0, c1], axis=1)
    return order, rects, zmin

  # -----------------------------------------------------------------------------------------
  def _shade_sky(self, rays: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """f32[3, n] sky colour planes: horizon-to-zenith gradient and clouds."""
    norm = np.sqrt(rays[0] * rays[0] + rays[1] * rays[1] + rays[2] * rays[2])
    el = rays[2] / norm
    mix = np.clip(el * np.float32(2.5), 0.0, 1.0)[None]
    col = self.sky_horizon[:, None] + (self.sky_zenith - self.sky_horizon)[:, None] * mix
    # Clouds on a plane 800 m up (they move very slightly with translation, like real ones).
    up = np.flatnonzero(rays[2] > 0.02 * norm)
    if up.size:
      k = np.float32(800.0 - centre[2]) / rays[2, up]
      dx, dy = k * rays[0, up], k * rays[1, up]
      origin = (float(centre[0]), float(centre[1]))
      world = self.world
      dens = world.coarse.sample(dx, dy, 2, origin) + 0.6 * world.mid.sample(
          dx * 0.2, dy * 0.2, 7, (origin[0] * 0.2, origin[1] * 0.2))
      # Faded towards the horizon, where the cloud plane would alias into fine stripes.
      fade = np.clip(el[up] * np.float32(5.0) - np.float32(0.1), 0.0, 1.0)
      cloud = (np.clip(dens * np.float32(0.45) - np.float32(0.1), 0.0, 0.85) * fade)[None]
      col[:, up] += (np.float32(235.0) - col[:, up]) * cloud
    return col

  def _shade_ground(self, rays: np.ndarray, t: np.ndarray, centre: np.ndarray,
                    flat_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(palette index i32[n], scale f32[n]) of ground pixels with rays f32[3, n], z-depth t."""
    n = t.size
    if n == 0:
      return np.zeros(0, np.int32), np.zeros(0, np.float32)
    world = self.world
    origin = (float(centre[0]), float(centre[1]))
    dx = t * rays[0]  # f32 offsets from the camera; absolute positions only through `origin`
    dy = t * rays[1]
    # Mip level of the 2 cm tile from the pixel footprint: lateral size / grazing^(1/4), between
    # the lateral and the (stretched) longitudinal size; sharp near, a little aliasing far.
    norm = self.ray_norm[flat_index]
    lateral = t * norm * self.pixel_angle[flat_index]
    grazing = np.maximum(-rays[2] / norm, np.float32(1e-3))
    foot = lateral / np.sqrt(np.sqrt(grazing))
    fine_tile, mid_tile, coarse_tile = world.ground_tiles
    num_levels = len(fine_tile.levels)
    level = np.clip(np.log2(np.maximum(foot * np.float32(1.0 / fine_tile.texel_m), 1.0)) + 0.5,
                    0, num_levels - 1).astype(np.int8)
    order = np.argsort(level, kind="stable")
    bounds = np.searchsorted(level[order], np.arange(num_levels + 1))
    fine = np.empty(n, np.float32)
    mid = np.empty(n, np.float32)
    mid_shift = int(round(math.log2(mid_tile.texel_m / fine_tile.texel_m)))
    for lvl in range(num_levels):
      sel = order[bounds[lvl]:bounds[lvl + 1]]
      if sel.size:
        sx, sy = dx[sel], dy[sel]
        fine[sel] = fine_tile.sample(sx, sy, lvl, origin)
        mid[sel] = mid_tile.sample(sx, sy, lvl - mid_shift, origin)
    coarse = coarse_tile.sample(dx, dy, 0, origin)

    # Offsets from the nearest road centre lines (line positions relative to the camera).
    adx = world.road_offsets_rel(dx, origin[0], 0)
    ady = world.road_offsets_rel(dy, origin[1], 1)
    on_ns = adx < ROAD_HALF_M  # on a north-south road (it runs along y)
    on_ew = ady < ROAD_HALF_M
    road = on_ns | on_ew
    near_d = np.minimum(adx, ady)
    # Lane markings on road segments (not inside intersections): lateral offset `lat`,
    # longitudinal world coordinate `lon`, distance `to_x` from the crossing road's kerb.
    seg = on_ns ^ on_ew
    lat = np.where(on_ns, adx, ady)
    lon = np.where(on_ns, dy + np.float32(origin[1] % 9.0), dx + np.float32(origin[0] % 9.0))
    to_x = np.where(on_ns, ady, adx) - np.float32(ROAD_HALF_M)
    inner = lat < LANE_EDGE_M
    style = world.style
    centre_line = seg & (lat < 0.08) & (to_x > 6.0)
    if style.centre_line == "dashed":
      centre_line &= lon - np.floor(lon * np.float32(1 / 9.0)) * np.float32(9.0) < 3.0
    elif style.centre_line == "none":
      centre_line[:] = False
    marking = np.zeros(n, bool)  # the other markings (disjoint from the centre line)
    if style.edge_lines:
      marking |= (np.abs(lat - LANE_EDGE_M) < 0.07) & (to_x > 1.0)
    if style.crossings:
      marking |= inner & (to_x > 1.0) & (to_x < 1.5)  # stop lines
      marking |= inner & (to_x > 2.0) & (to_x < 5.0) & (lat - np.floor(lat) < 0.5)  # zebras
    marking &= seg

    src = np.full(n, ASPHALT, np.int32)
    contrast = style.asphalt_contrast
    scale = np.float32(1.0) + np.float32(0.24 * contrast) * fine + \
        np.float32(0.14 * contrast) * mid + np.float32(0.06 * contrast) * coarse
    walk = np.flatnonzero(~road & (near_d < ROAD_HALF_M + SIDEWALK_M))
    if walk.size:
      # Concrete slabs with joints every 1.25 m (joints fade once a pixel covers 5 cm).
      wx = dx[walk] + np.float32(origin[0] % 1.25)
      wy = dy[walk] + np.float32(origin[1] % 1.25)
      jx = wx - np.floor(wx * np.float32(0.8)) * np.float32(1.25)
      jy = wy - np.floor(wy * np.float32(0.8)) * np.float32(1.25)
      joint = ((jx < 0.03) | (jy < 0.03)) & (foot[walk] < 0.05)
      scale[walk] = (1.0 + np.float32(0.09) * fine[walk] + np.float32(0.08) * mid[walk]) * \
          np.where(joint, np.float32(0.72), np.float32(1.0))
      src[walk] = np.where(near_d[walk] < ROAD_HALF_M + 0.2, KERB, SIDEWALK)
    yard = np.flatnonzero(~road & (near_d >= ROAD_HALF_M + SIDEWALK_M))
    if yard.size:
      m = mid[yard]
      dirt = np.clip(0.5 + 0.5 * m + 0.4 * coarse[yard], 0.0, 1.0)
      src[yard] = YARD + (dirt * np.float32(_YARD_SHADES - 1) + np.float32(0.5)).astype(np.int32)
      scale[yard] = 1.0 + np.float32(0.22) * fine[yard] + np.float32(0.12) * m
    for mask, material in ((marking, MARKING), (centre_line, CENTRE_MARKING)):
      mark = np.flatnonzero(mask)
      if mark.size:
        src[mark] = material
        scale[mark] = 1.0 + np.float32(0.05) * fine[mark]
    scale *= np.float32(0.62 + 0.38 * max(float(world.sun[2]), 0.0))
    return src, scale

  def _shade_boxes(self, boxes: Boxes, lo_rel: np.ndarray, hi_rel: np.ndarray, ids: np.ndarray,
                   axis: np.ndarray, rays: np.ndarray, t: np.ndarray, centre: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(palette index i32[n], scale f32[n], indices of unlit/unfogged FLAT pixels) of box pixels.

    `axis` i8[n] is the axis of the face each ray entered through (from the slab test); the ray
    enters the high face when it travels towards -axis.
    """
    n = ids.size
    world = self.world
    px, py, pz = t * rays[0], t * rays[1], t * rays[2]  # hit points relative to the camera
    ax0 = axis == 0
    vertical = axis < 2
    ray_on_axis = np.where(ax0, rays[0], np.where(vertical, rays[1], rays[2]))
    face = axis + np.int8(3) * (ray_on_axis < 0).view(np.int8)  # 0-2: low faces, 3-5: high
    kind = np.take(boxes.kind, ids)
    z = pz + np.float32(centre[2])  # height above the ground
    below_top = np.take(hi_rel[:, 2], ids) - pz  # metres under the box top
    # Facade coordinates: horizontal offset from the box corner (y on x-faces, x otherwise).
    along = np.where(ax0, py - np.take(lo_rel[:, 1], ids), px - np.take(lo_rel[:, 0], ids))
    # Detail texture: the 16 cm tile (times the style's facade scale) in box coordinates (level 2
    # beyond 50 m against aliasing);
    # a per-box offset decorrelates neighbouring boxes.
    offset = (np.arange(len(boxes), dtype=np.float32) * np.float32(37.3))
    key = along + np.take(offset, ids)
    zkey = z + np.float32(7.0) * face.astype(np.float32)
    facade = world.facade_tile
    tex = facade.sample(key, zkey, 0, rotate=False)
    far = np.flatnonzero(t >= 50.0)
    if far.size:
      tex[far] = facade.sample(key[far], zkey[far], 2, rotate=False)
    scale = np.float32(1.0) + np.float32(0.12 * world.style.facade_contrast) * tex
    src = ids.astype(np.int32) + _BOX_COLOR0

    param = np.take(np.ascontiguousarray(boxes.param.T), ids, axis=1)  # [4, n]
    bld = (kind == BUILDING) & vertical
    if bld.any():
      spacing, win_w, floor_h, shop = param
      spacing = np.where(bld, spacing, np.float32(1.0))
      floor_h = np.where(bld, floor_h, np.float32(1.0))
      wu = np.abs(along - np.floor(along / spacing) * spacing - np.float32(0.5) * spacing)
      wz = z - np.floor(z / floor_h) * floor_h
      storey = bld & (z > floor_h) & (below_top > 0.8)
      half = np.float32(0.5) * win_w
      window = storey & (wu < half) & (wz > 0.9) & (wz < 0.9 + 0.5 * floor_h)
      shop_u = along - np.floor(along * np.float32(0.2)) * np.float32(5.0)
      window |= bld & (shop > 0.5) & (z > 0.4) & (z < 2.8) & (shop_u > 0.6)  # shop fronts
      sill = storey & (wz > 0.8) & (wz < 0.9) & (wu < half + np.float32(0.1))
      np.copyto(src, GLASS, where=window)
      np.copyto(scale, np.float32(1.0) + np.float32(0.5) * np.clip(tex, -1.0, 1.0), where=window)
      np.copyto(src, SILL, where=sill)
      scale[bld & (below_top < 0.5)] *= np.float32(0.8)  # cornice band at the roof line
    car = kind == CAR
    if car.any():
      cabin = car & (param[0] > 0.5)
      above_bottom = pz - np.take(lo_rel[:, 2], ids)
      src[cabin & vertical & (above_bottom > 0.05) & (below_top > 0.08)] = CAR_GLASS  # windows
      src[car & ~cabin & (z < 0.3)] = WHEEL
    canopy = np.flatnonzero(kind == CANOPY)
    if canopy.size:
      leaves = world.fine.sample(along[canopy] * 0.3, z[canopy] * 0.3 + 5.0 * face[canopy], 2)
      scale[canopy] = np.clip(0.75 + 0.35 * leaves, 0.3, 1.4)

    # Lambert shading: the normal of face f is +-e_axis, so n . sun is a six-entry table.
    sun = world.sun
    lambert = np.concatenate([-sun, sun]).clip(0.0, None).astype(np.float32)
    scale *= np.float32(0.58) + np.float32(0.42) * lambert[face]
    flat = np.flatnonzero(kind == FLAT)
    scale[flat] = 1.0  # unlit (and unfogged, see render): geometry tests
    return src, scale, flat

  # -----------------------------------------------------------------------------------------
  def finish(self, rgb: np.ndarray, gain: float, noise_rng: np.random.Generator) -> np.ndarray:
    """u8[H, W, 3]: optics blur, exposure gain, vignetting, sensor noise, quantisation."""
    img = cv2.GaussianBlur(rgb, (0, 0), self.blur_sigma)
    oy, ox = noise_rng.integers(0, 64, 2)
    img *= np.float32(gain) * self.vignette
    img += self.noise[oy:oy + self.height, ox:ox + self.width]
    return cv2.convertScaleAbs(img)  # rounds and saturates to u8 (values are >= 0 before noise)


# ---------------------------------------------------------------------------------------------
# Trajectories.


def _turn_profile(d: float, steps: int = 4000) -> tuple[float, np.ndarray]:
  """Arc length L of a 90-degree sin^2-curvature turn whose corner offset is `d`, and the unit
  shape: f64[steps + 1, 3] (forward, lateral, heading) for a left turn of length 1 (scale by L)."""
  s = np.linspace(0.0, 1.0, steps + 1)
  # kappa(s) = pi sin^2(pi s) on a unit length: heading = integral = pi/2 (s - sin(2 pi s)/(2 pi)).
  heading = 0.5 * math.pi * (s - np.sin(2 * math.pi * s) / (2 * math.pi))
  ds = 1.0 / steps
  fwd = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)])
  lat = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)])
  unit_d = fwd[-1]  # == lat[-1] by symmetry
  return d / unit_d, np.stack([fwd, lat, heading], 1)


_DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # heading index 0..3 = +x, +y, -x, -y


@dataclasses.dataclass
class Trajectory:
  """Ego (camera-2 centre) poses in the city frame at 10 Hz."""

  ego_to_world: np.ndarray  # f64[N, 4, 4]
  speed: np.ndarray  # f64[N] m/s
  gain: np.ndarray  # f64[N] exposure gain


def path_length(traj: Trajectory) -> float:
  """Metres driven (planar polyline length of the ego positions)."""
  xy = traj.ego_to_world[:, :2, 3]
  return float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))


def make_trajectory(world: World, name: str, frames: int, seed: int = 0, *, shake: bool = False,
                    exposure: bool = False) -> Trajectory:
  """A car-like drive of `frames` frames inside the region of sequence `name`.

  Test sequences with at least their default frame count are redrawn (deterministically, next
  sub-seed) until they drive `MIN_TEST_PATH_M`, so that every devkit length up to 800 m is scored.
  """
  if name not in REGIONS:
    raise ValueError(f"unknown synthetic sequence {name!r}; known: {sorted(REGIONS)}")
  need = MIN_TEST_PATH_M if name in TEST_SEQUENCES and frames >= DEFAULT_FRAMES[name] else 0.0
  for attempt in range(64):
    rng = np.random.default_rng([seed, int(name), 5107, attempt])
    traj = _drive(world, name, frames, rng, shake=shake, exposure=exposure)
    if path_length(traj) >= need:
      return traj
  raise RuntimeError(f"synthetic sequence {name}: no route of {frames} frames reached {need} m")


def _drive(world: World, name: str, frames: int, rng: np.random.Generator, *, shake: bool,
           exposure: bool) -> Trajectory:
  i0, i1, j0, j1 = REGIONS[name]
  need_m = frames / FRAME_RATE_HZ * 15.0 + 60.0  # at most 15 m/s: enough road for `frames`

  # Route on the grid graph: no U-turns, straight 40%, left/right 30% each (renormalised).
  node = np.array([rng.integers(i0, i1 + 1), rng.integers(j0, j1 + 1)])
  heading = int(rng.integers(0, 4))
  nodes, headings = [node.copy()], []
  length = 0.0

  def inside(nd):
    return i0 <= nd[0] <= i1 and j0 <= nd[1] <= j1

  while length < need_m + 200.0:
    options, probs = [], []
    for turn, prob in ((0, 0.4), (1, 0.3), (-1, 0.3)):
      h = (heading + turn) % 4
      if inside(node + _DIRS[h]):
        options.append(h), probs.append(prob)
    if not options:  # dead end of the region (corner): the only way out is a turn back
      options, probs = [(heading + 1) % 4, (heading - 1) % 4], [0.5, 0.5]
      options = [h for h in options if inside(node + _DIRS[h])] or [(heading + 2) % 4]
      probs = [1.0] * len(options)
    probs = np.array(probs) / np.sum(probs)
    heading = int(options[rng.choice(len(options), p=probs)])
    nxt = node + _DIRS[heading]
    length += float(np.linalg.norm(world.node_xy(*nxt) - world.node_xy(*node)))
    headings.append(heading)
    nodes.append(nxt.copy())
    node = nxt

  # Dense path: pieces of straight lane and turns, sampled every DS metres.
  DS = 0.05
  xs, ys, hs, ks = [], [], [], []  # positions, heading, curvature
  stops = []  # arc-length positions of planned stops, with their dwell times

  def emit_straight(p0, p1, h):
    seg = np.linalg.norm(p1 - p0)
    m = max(int(seg / DS), 1)
    s = np.arange(m) / m
    xs.append(p0[0] + s * (p1[0] - p0[0])), ys.append(p0[1] + s * (p1[1] - p0[1]))
    hs.append(np.full(m, h)), ks.append(np.zeros(m))

  def lane_point(nd_xy, h_idx, lam):
    e = _DIRS[h_idx].astype(np.float64)
    nrm = np.array([-e[1], e[0]])
    return nd_xy + lam * e - LANE_OFFSET_M * nrm

  start = lane_point(world.node_xy(*nodes[0]), headings[0], rng.uniform(15.0, 40.0))
  cursor = start
  h_angle = headings[0] * math.pi / 2
  h_current = headings[0]
  total = 0.0
  for k in range(1, len(headings)):
    h_in, h_out = headings[k - 1], headings[k]
    nd = world.node_xy(*nodes[k])
    turn = (h_out - h_in) % 4  # 0 straight, 1 left, 3 right
    stop_here = rng.random() < 0.3
    if turn == 0:
      if stop_here:
        stop_pt = lane_point(nd, h_in, -(ROAD_HALF_M + 2.0))
        stops.append((total + np.linalg.norm(stop_pt - cursor), rng.uniform(1.0, 5.0)))
      continue
    d = rng.uniform(9.0, 13.0) if turn == 1 else rng.uniform(7.0, 9.0)
    lam = LANE_OFFSET_M - d if turn == 1 else -(LANE_OFFSET_M + d)
    t_start = lane_point(nd, h_in, lam)
    emit_straight(cursor, t_start, h_angle)
    total += np.linalg.norm(t_start - cursor)
    if stop_here:
      # At the stop line, or just before the turn when the turn starts earlier.
      stops.append((total - max(0.0, lam + ROAD_HALF_M + 2.0) - 0.5, rng.uniform(1.0, 5.0)))
    arc, shape = _turn_profile(d)
    sign = 1.0 if turn == 1 else -1.0
    e = _DIRS[h_in].astype(np.float64)
    nrm = np.array([-e[1], e[0]])
    m = max(int(arc / DS), 2)
    idx = np.linspace(0, len(shape) - 1, m + 1)[:-1]
    fwd = np.interp(idx, np.arange(len(shape)), shape[:, 0]) * arc
    lat = np.interp(idx, np.arange(len(shape)), shape[:, 1]) * arc * sign
    hed = np.interp(idx, np.arange(len(shape)), shape[:, 2]) * sign
    xs.append(t_start[0] + fwd * e[0] + lat * nrm[0]), ys.append(t_start[1] + fwd * e[1] + lat * nrm[1])
    hs.append(h_angle + hed)
    ks.append(sign * math.pi / arc * np.sin(math.pi * idx / (len(shape) - 1)) ** 2)
    total += arc
    h_angle += sign * math.pi / 2
    cursor = lane_point(nd, h_out, (LANE_OFFSET_M + d) if turn == 3 else (d - LANE_OFFSET_M))
    h_current = h_out
    if total > need_m:
      break
  end = cursor + _DIRS[h_current] * max(need_m - total + 50.0, 50.0)
  emit_straight(cursor, end, h_angle)
  x, y = np.concatenate(xs), np.concatenate(ys)
  hd, kappa = np.concatenate(hs), np.concatenate(ks)
  s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])

  # Lateral wander within the lane: offset delta(s), heading += atan2(delta', 1 - kappa delta).
  amp, wl, ph = rng.uniform(0.08, 0.25), rng.uniform(60, 160), rng.uniform(0, 2 * math.pi)
  delta = amp * np.sin(2 * math.pi * s / wl + ph)
  ddelta = amp * 2 * math.pi / wl * np.cos(2 * math.pi * s / wl + ph)
  x = x - delta * np.sin(hd)
  y = y + delta * np.cos(hd)
  hd = hd + np.arctan2(ddelta, 1.0 - kappa * delta)

  # Speed profile: per-stretch targets, lateral-acceleration limit (3 m/s^2), stops; then
  # acceleration (2.5 m/s^2) and braking (3.5 m/s^2) limits by forward/backward passes over v^2.
  seg_breaks = np.sort(rng.uniform(0, s[-1], max(int(s[-1] / 150), 1)))
  targets = rng.uniform(7.0, 15.0, len(seg_breaks) + 1)
  v_lim = targets[np.searchsorted(seg_breaks, s)]
  v_lim = np.minimum(v_lim, np.sqrt(3.0 / np.maximum(np.abs(kappa), 1e-6)))
  stop_idx = []
  for pos, dwell in stops:
    i = int(np.clip(np.searchsorted(s, pos), 0, len(s) - 1))
    v_lim[i] = 0.0
    stop_idx.append((i, dwell))
  start_still = rng.random() < 0.4
  if start_still:
    v_lim[0] = 0.0
  ds = np.diff(s)
  v2 = (v_lim ** 2).tolist()
  acc_step, brake_step = (2 * 2.5 * ds).tolist(), (2 * 3.5 * ds).tolist()
  for i in range(1, len(v2)):
    v2[i] = min(v2[i], v2[i - 1] + acc_step[i - 1])
  for i in range(len(v2) - 2, -1, -1):
    v2[i] = min(v2[i], v2[i + 1] + brake_step[i])
  v = np.sqrt(np.array(v2))
  dt = ds / np.maximum(0.5 * (v[1:] + v[:-1]), 1e-3)
  t_path = np.concatenate([[0.0], np.cumsum(dt)])
  # Insert the dwell of every stop (a duplicated sample with later time).
  s_aug, t_aug = s.copy(), t_path.copy()
  if start_still:
    stop_idx.append((0, rng.uniform(0.5, 2.0)))
  for i, dwell in sorted(stop_idx, reverse=True):
    t_aug[i + 1:] += dwell
    s_aug = np.insert(s_aug, i + 1, s_aug[i])
    t_aug = np.insert(t_aug, i + 1, t_aug[i] + dwell)
  times = np.arange(frames) / FRAME_RATE_HZ
  if t_aug[-1] < times[-1]:
    raise RuntimeError(f"synthetic sequence {name}: the route is too short for {frames} frames")
  s_f = np.interp(times, t_aug, s_aug)
  px, py = np.interp(s_f, s, x), np.interp(s_f, s, y)
  yaw = np.interp(s_f, s, np.unwrap(hd))
  speed = np.gradient(s_f, times) if frames > 1 else np.zeros(1)
  accel = np.gradient(speed, times) if frames > 1 else np.zeros(1)

  # Body motion: pitch with acceleration (nose up when accelerating), optional vibration.
  pitch = -np.deg2rad(0.25) * _smooth(accel, 5)
  roll = np.zeros(frames)
  bounce = np.zeros(frames)
  if shake:
    amp_scale = 0.4 + 0.6 * np.clip(speed / 10.0, 0, 1.5)
    for arr, amp_deg in ((pitch, 1.0), (roll, 0.7)):
      for _ in range(3):
        f, phase = rng.uniform(0.6, 3.5), rng.uniform(0, 2 * math.pi)
        arr += np.deg2rad(amp_deg / 3) * amp_scale * np.sin(2 * math.pi * f * times + phase)
      arr += np.deg2rad(amp_deg * 0.3) * amp_scale * _smooth(rng.standard_normal(frames), 2)
    bounce = 0.015 * amp_scale * _smooth(rng.standard_normal(frames), 2)
  gain = np.ones(frames)
  if exposure:
    log_gain = np.zeros(frames)
    for i in range(1, frames):
      log_gain[i] = 0.85 * log_gain[i - 1] + rng.normal(0, 0.07)
      if rng.random() < 0.02:  # an auto-exposure step
        log_gain[i] += rng.choice([-1, 1]) * rng.uniform(0.15, 0.3)
    gain = np.exp(np.clip(log_gain, -0.6, 0.6))

  poses = np.zeros((frames, 4, 4))
  poses[:, :3, :3] = _rot_zyx(yaw, pitch, roll)
  poses[:, 0, 3], poses[:, 1, 3] = px, py
  poses[:, 2, 3] = CAMERA_HEIGHT_M + bounce
  poses[:, 3, 3] = 1.0
  return Trajectory(ego_to_world=poses, speed=speed, gain=gain)


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
  if len(x) < 2:
    return x.copy()
  radius = int(3 * sigma) + 1
  k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
  k /= k.sum()
  return np.convolve(np.pad(x, radius, mode="edge"), k, mode="valid")


def _rot_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
  """f64[N, 3, 3] R = Rz(yaw) Ry(pitch) Rx(roll)."""
  cy, sy = np.cos(yaw), np.sin(yaw)
  cp, sp = np.cos(pitch), np.sin(pitch)
  cr, sr = np.cos(roll), np.sin(roll)
  r = np.empty(yaw.shape + (3, 3))
  r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
  r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
  r[..., 2, 0], r[..., 2, 1], r[..., 2, 2] = -sp, cp * sr, cp * cr
  return r


# ---------------------------------------------------------------------------------------------
# Calibration and the KITTI files.


def camera_matrices(image_size: tuple[int, int] = IMAGE_SIZE) -> dict[str, np.ndarray]:
  """P0..P3 (f64[3, 4]) for `image_size`; a non-native size rescales K by the pixel-centre rule."""
  s_x, s_y = image_size[0] / IMAGE_SIZE[0], image_size[1] / IMAGE_SIZE[1]
  K = np.array([[FX * s_x, 0.0, (CX + 0.5) * s_x - 0.5],
                [0.0, FY * s_y, (CY + 0.5) * s_y - 0.5],
                [0.0, 0.0, 1.0]])
  K_native = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
  out = {}
  for key, column in (("P0", (0.0, 0.0, 0.0)), ("P1", P1_COLUMN), ("P2", P2_COLUMN), ("P3", P3_COLUMN)):
    t = np.linalg.solve(K_native, np.array(column))  # the camera offset in metres
    out[key] = np.concatenate([K, (K @ t)[:, None]], axis=1)
  return out


def calib_text(image_size: tuple[int, int] = IMAGE_SIZE) -> str:
  mats = camera_matrices(image_size)
  lines = [f"{k}: {kitti_layout.format_matrix_line(mats[k])}" for k in ("P0", "P1", "P2", "P3")]
  lines.append("Tr: " + kitti_layout.format_matrix_line(np.array(TR_VELO_TO_CAM)))
  return "\n".join(lines) + "\n"


def cam_poses(traj: Trajectory, image_size: tuple[int, int] = IMAGE_SIZE
              ) -> tuple[np.ndarray, np.ndarray]:
  """(camera-2 -> city f64[N, 4, 4] for rendering, KITTI camera-0 poses f64[N, 4, 4]).

  cam2 -> city = ego_to_world @ C (C = cam_to_ego maps camera points into ego; the ego origin is
  the camera-2 centre). X_cam2 = X_cam0 + t2, so cam0 -> city = (cam2 -> city) @ [I | t2]. KITTI
  poses are relative to the first camera-0 pose.
  """
  P2 = camera_matrices(image_size)["P2"]
  t2 = np.linalg.solve(P2[:, :3], P2[:, 3])
  cam_to_ego = kitti_layout.CAM_TO_EGO
  cam2_to_world = traj.ego_to_world @ cam_to_ego
  shift = np.eye(4)
  shift[:3, 3] = t2
  cam0_to_world = cam2_to_world @ shift
  return cam2_to_world, np.linalg.inv(cam0_to_world[0]) @ cam0_to_world


def poses_text(poses: np.ndarray) -> str:
  return "".join(kitti_layout.format_matrix_line(p[:3]) + "\n" for p in poses)


def times_text(frames: int) -> str:
  return "".join(f"{i / FRAME_RATE_HZ:.6e}\n" for i in range(frames))


# ---------------------------------------------------------------------------------------------
# Generation (resumable, atomic per sequence).


def _params(name: str, frames: int, seed: int, shake: bool, exposure: bool,
            image_size: tuple[int, int], style: str = "default") -> dict:
  return {"generator_version": GENERATOR_VERSION, "sequence": name, "frames": int(frames),
          "seed": int(seed), "shake": bool(shake), "exposure": bool(exposure),
          "image_size": [int(image_size[0]), int(image_size[1])], "style": str(style)}


_PARAMS_FILE = "synthetic.json"


def _read_params(seq_dir: str) -> dict | None:
  """The parameters recorded in `seq_dir`, None when unreadable.

  Folders written before styles existed record no style: they are the default look.
  """
  try:
    with open(os.path.join(seq_dir, _PARAMS_FILE)) as f:
      recorded = json.load(f)
  except (OSError, ValueError):
    return None
  if isinstance(recorded, dict):
    recorded.setdefault("style", "default")
  return recorded


# Fast lossless PNG: zlib level 1, Huffman-only with the SUB filter (~12 ms, ~0.7 MB per frame,
# about KITTI's size; plain level 1 takes ~28 ms). The filter flag needs OpenCV >= 4.11.
_PNG_FLAGS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
              cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
  _PNG_FLAGS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
_MARKER = ".complete"

# Per-process caches for the worker pool.
_WORKER: dict = {}


def _worker_init():
  cv2.setNumThreads(1)  # one core per worker (the fps figure is per core)


def _scene(seed: int, image_size: tuple[int, int], style: str):
  key = (seed, tuple(image_size), style)
  if _WORKER.get("key") != key:
    world = World(seed, style)
    K = camera_matrices(image_size)["P2"][:, :3]
    _WORKER.update(key=key, world=world, renderer=Renderer(world, K, image_size), traj={})
  return _WORKER["renderer"]


def render_frames(task: dict) -> tuple[str, int, float]:
  """Renders frames task["frames"] of one sequence into task["dir"]/image_2 (one PNG each).

  Returns (sequence, frames rendered, CPU seconds of this process): frames per CPU-second is the
  per-core speed whatever else shares the machine.
  """
  p = task["params"]
  renderer = _scene(p["seed"], tuple(p["image_size"]), p["style"])
  tkey = (p["sequence"], p["frames"], p["shake"], p["exposure"])
  if tkey not in _WORKER["traj"]:
    traj = make_trajectory(renderer.world, p["sequence"], p["frames"], p["seed"], shake=p["shake"],
                           exposure=p["exposure"])
    _WORKER["traj"][tkey] = (traj, cam_poses(traj, tuple(p["image_size"]))[0])
  traj, cam2_to_world = _WORKER["traj"][tkey]
  image_dir = os.path.join(task["dir"], "image_2")
  start = time.process_time()
  for i in task["frames"]:
    image = render_image(renderer, cam2_to_world[i], traj.gain[i], p["seed"], int(p["sequence"]), i)
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), _PNG_FLAGS)
    if not ok:
      raise RuntimeError(f"PNG encoding failed for frame {i} of sequence {p['sequence']}")
    kitti_layout.write_atomic(os.path.join(image_dir, f"{i:06d}.png"), png.tobytes())
  return p["sequence"], len(task["frames"]), time.process_time() - start


def render_image(renderer: Renderer, cam2_to_world: np.ndarray, gain: float, seed: int,
                 seq_index: int, frame: int) -> np.ndarray:
  """u8[H, W, 3] RGB of one frame (deterministic in seed, sequence and frame)."""
  rgb, _ = renderer.render(cam2_to_world)
  return renderer.finish(rgb, gain, np.random.default_rng([seed, seq_index, frame, 77]))


def _is_complete(seq_dir: str, poses_path: str, params: dict) -> bool | dict:
  """True when `seq_dir` is complete with `params`; the recorded params when they differ."""
  recorded = _read_params(seq_dir)
  if recorded is None:
    return False
  if not os.path.isfile(os.path.join(seq_dir, _MARKER)) or not os.path.isfile(poses_path):
    return False
  return True if recorded == params else recorded


def generate(out_dir: str, sequences=SEQUENCES, frames: int | None = None, seed: int = 0,
             workers: int = 2, progress: bool = True, *, shake: bool = False,
             exposure: bool = False, overwrite: bool = False, style: str = "default",
             _image_size: tuple[int, int] = IMAGE_SIZE) -> dict:
  """Writes the synthetic KITTI-layout root `out_dir`; returns a summary dict.

  `frames` None keeps `DEFAULT_FRAMES` per sequence. `style` names the look (a `STYLES` preset);
  it changes the images only, not the poses. Complete sequences generated with the same
  parameters are skipped; a complete sequence with different parameters is an error unless
  `overwrite`. An interrupted sequence lives in ``sequences/.NN.partial`` (invisible to the
  reader) and resumes from its finished frames. `_image_size` is for tests only.
  """
  get_style(style)  # unknown names fail before anything is written
  sequences = [str(s) for s in sequences]
  for name in sequences:
    if name not in REGIONS:
      raise ValueError(f"unknown synthetic sequence {name!r}; known: {sorted(REGIONS)}")
  seq_root = os.path.join(out_dir, "sequences")
  pose_root = os.path.join(out_dir, "poses")
  os.makedirs(seq_root, exist_ok=True)
  os.makedirs(pose_root, exist_ok=True)

  jobs, skipped = {}, []
  for name in sequences:
    n = int(frames if frames else DEFAULT_FRAMES[name])
    if n < 2:
      raise ValueError(f"frames: expected >= 2 per sequence, got {n}")
    params = _params(name, n, seed, shake, exposure, _image_size, style)
    final = os.path.join(seq_root, name)
    state = _is_complete(final, os.path.join(pose_root, f"{name}.txt"), params)
    if state is True:
      skipped.append(name)
      continue
    if isinstance(state, dict) and not overwrite:
      raise ValueError(f"{final}: already generated with {state}, requested {params}; use another "
                       "--out, delete it, or pass overwrite=True")
    if os.path.isdir(final) and not os.path.isfile(os.path.join(final, _PARAMS_FILE)):
      # Never replace a sequence this generator did not write (e.g. a real KITTI root).
      raise ValueError(f"{final}: exists and was not written by data_prep.synthetic (no "
                       f"{_PARAMS_FILE}); refusing to replace it; use another --out")
    partial = os.path.join(seq_root, f".{name}.partial")
    reuse = _read_params(partial) == params
    if not reuse:
      shutil.rmtree(partial, ignore_errors=True)
      os.makedirs(os.path.join(partial, "image_2"))
      kitti_layout.write_atomic(os.path.join(partial, _PARAMS_FILE), json.dumps(params, indent=1))
    done = {f for f in os.listdir(os.path.join(partial, "image_2")) if f.endswith(".png")}
    todo = [i for i in range(n) if f"{i:06d}.png" not in done]
    jobs[name] = dict(params=params, partial=partial, final=final, todo=todo, left=len(todo))

  chunk = 25
  tasks = [dict(params=j["params"], dir=j["partial"], frames=j["todo"][k:k + chunk])
           for j in jobs.values() for k in range(0, len(j["todo"]), chunk)]
  total_frames = sum(len(t["frames"]) for t in tasks)
  busy = 0.0
  wall0 = time.perf_counter()
  bar = None
  if progress:
    from tqdm import tqdm
    bar = tqdm(total=total_frames, unit="frame", desc="synthetic", dynamic_ncols=True)

  def finished(name, count, seconds):
    nonlocal busy
    busy += seconds
    if bar is not None:
      bar.update(count)
    jobs[name]["left"] -= count
    if jobs[name]["left"] == 0:
      _finalise(jobs[name], pose_root, seed, shake, exposure, _image_size)

  for name, j in jobs.items():  # sequences whose frames were all rendered before an interruption
    if j["left"] == 0:
      _finalise(j, pose_root, seed, shake, exposure, _image_size)
  if tasks:
    if workers <= 1:
      for task in tasks:
        finished(*render_frames(task))
    else:
      ctx = multiprocessing.get_context("spawn")
      with ctx.Pool(workers, initializer=_worker_init) as pool:
        for result in pool.imap_unordered(render_frames, tasks):
          finished(*result)
  if bar is not None:
    bar.close()
  wall = time.perf_counter() - wall0
  summary = {"out_dir": out_dir, "generated": sorted(jobs), "skipped": skipped,
             "frames_rendered": total_frames, "wall_s": wall,
             "fps_per_core": total_frames / busy if busy > 0 else float("nan"),
             "fps_wall": total_frames / wall if wall > 0 and total_frames else float("nan")}
  return summary


def _finalise(job: dict, pose_root: str, seed: int, shake: bool, exposure: bool,
              image_size: tuple[int, int]) -> None:
  """Writes calib/times/poses, then renames the partial folder into place (the commit point)."""
  p = job["params"]
  name, n = p["sequence"], p["frames"]
  partial, final = job["partial"], job["final"]
  pngs = [f for f in os.listdir(os.path.join(partial, "image_2")) if f.endswith(".png")]
  if len(pngs) != n:
    raise RuntimeError(f"{partial}: {len(pngs)} frames rendered, expected {n}")
  traj = make_trajectory(World(seed), name, n, seed, shake=shake, exposure=exposure)  # any style
  _, cam0 = cam_poses(traj, image_size)
  kitti_layout.write_atomic(os.path.join(partial, "calib.txt"), calib_text(image_size))
  kitti_layout.write_atomic(os.path.join(partial, "times.txt"), times_text(n))
  kitti_layout.write_atomic(os.path.join(pose_root, f"{name}.txt"), poses_text(cam0))
  kitti_layout.write_atomic(os.path.join(partial, _MARKER), "")
  if os.path.isdir(final):
    shutil.rmtree(final)
  os.replace(partial, final)


# ---------------------------------------------------------------------------------------------
# CLI.


def benchmark(frames: int = 20, seed: int = 0, image_size: tuple[int, int] = IMAGE_SIZE,
              style: str = "default") -> dict:
  """Renders `frames` frames of sequence 00 on this core (single-threaded OpenCV); timings."""
  cv2.setNumThreads(1)
  world = World(seed, style)
  renderer = Renderer(world, camera_matrices(image_size)["P2"][:, :3], image_size)
  traj = make_trajectory(world, "00", max(frames, 2), seed)
  cam2, _ = cam_poses(traj, image_size)
  render_image(renderer, cam2[0], 1.0, seed, 0, 0)  # warm the block cache
  t_render = t_png = 0.0
  wall0, cpu0 = time.perf_counter(), time.process_time()
  for i in range(frames):
    t0 = time.process_time()
    image = render_image(renderer, cam2[i], traj.gain[i], seed, 0, i)
    t1 = time.process_time()
    cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), _PNG_FLAGS)
    t_png += time.process_time() - t1
    t_render += t1 - t0
  wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
  return {"frames": frames, "render_ms": 1e3 * t_render / frames, "png_ms": 1e3 * t_png / frames,
          "fps_per_core": frames / cpu, "fps_wall": frames / wall}


def _parse_size(text: str) -> tuple[int, int]:
  w, _, h = text.lower().partition("x")
  return int(w), int(h)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m data_prep.synthetic", description=__doc__.split("\n")[0])
  parser.add_argument("--out", help="KITTI root to write (sequences/, poses/)")
  parser.add_argument("--sequences", default=",".join(SEQUENCES),
                      help="comma-separated sequence names (default: 00-10)")
  parser.add_argument("--frames", type=int, default=0,
                      help="frames per sequence (default 0: DEFAULT_FRAMES per sequence)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--workers", type=int, default=2)
  parser.add_argument("--shake", action="store_true", help="NCLT-like pitch/roll vibration")
  parser.add_argument("--exposure", action="store_true", help="frame-to-frame exposure gain changes")
  parser.add_argument("--style", default="default", choices=sorted(STYLES), metavar="NAME",
                      help=f"look of the world, one of {', '.join(sorted(STYLES))} (default: "
                      "default); the poses do not depend on it")
  parser.add_argument("--overwrite", action="store_true",
                      help="regenerate sequences recorded with other parameters")
  parser.add_argument("--benchmark", type=int, default=0, metavar="N",
                      help="only time N frames on one core and print frames/s")
  parser.add_argument("--image-size", type=_parse_size, default=IMAGE_SIZE, help=argparse.SUPPRESS)
  parser.add_argument("--no-progress", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if not args.benchmark and not args.out:
    parser.error("--out is required (or --benchmark N)")
  if args.benchmark:
    stats = benchmark(args.benchmark, args.seed, args.image_size, args.style)
    print(f"benchmark {args.image_size[0]}x{args.image_size[1]}: render {stats['render_ms']:.1f} ms "
          f"+ png {stats['png_ms']:.1f} ms CPU per frame = {stats['fps_per_core']:.1f} frames/s per "
          f"core (CPU time; {stats['fps_wall']:.1f} frames/s wall on this machine)")
    return 0
  names = [s.strip() for s in args.sequences.split(",") if s.strip()]
  summary = generate(args.out, names, args.frames or None, args.seed, args.workers,
                     progress=not args.no_progress, shake=args.shake, exposure=args.exposure,
                     overwrite=args.overwrite, style=args.style, _image_size=args.image_size)
  print(f"synthetic KITTI root {args.out}: generated {summary['generated'] or 'nothing'}, "
        f"skipped (complete) {summary['skipped'] or 'none'}; {summary['frames_rendered']} frames "
        f"in {summary['wall_s']:.1f} s = {summary['fps_wall']:.1f} frames/s wall, "
        f"{summary['fps_per_core']:.1f} frames/s per core "
        f"({args.image_size[0]}x{args.image_size[1]})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
