"""The city: road grid, ground textures and the boxes of every block, generated from the seed.

A right-handed "city" frame: X east, Y north, Z up, ground at Z = 0.
- A grid of roads at irregular spacings (70-130 m): two lanes plus parking strips (5.5 m half
  width), kerbs, 3 m sidewalks, lane markings (drawn by the renderer), grass yards. The grid
  continues 4 roads past the mapped 17 x 10 so the view never reaches its end.
- Each block holds buildings along its sides (textured facades with window grids and shop
  fronts), parked cars, poles and trees; all are axis-aligned boxes generated lazily from a
  per-block seed (in the same order whatever the style), so any part of the city is reproducible
  on its own.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from data_prep.world.style import Style, get_style
from data_prep.world.textures import Tile, make_tiles

# Road cross-section (metres from the road centre line).
LANE_OFFSET_M = 1.75  # the car drives on the right lane
LANE_EDGE_M = 3.5  # edge line between the driving lane and the parking strip
ROAD_HALF_M = 5.5  # kerb
SIDEWALK_M = 3.0
BLOCK_INSET_M = ROAD_HALF_M + SIDEWALK_M  # block interior starts here
ROAD_SPACING_M = (70.0, 130.0)
NUM_ROADS = (17, 10)  # road lines along X (north-south roads) and along Y (east-west roads)

# Materials (box kinds).
BUILDING, CAR, POLE, TRUNK, CANOPY, FLAT = range(6)  # FLAT: unlit, unfogged (geometry tests)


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


class _BoxList:
  """Boxes collected one at a time (a block's contents), then stacked into `Boxes`."""

  def __init__(self):
    self.lo, self.hi, self.kind, self.color, self.param = [], [], [], [], []

  def add(self, lo, hi, kind: int, color, param=(0.0, 0.0, 0.0, 0.0)) -> None:
    self.lo.append(lo), self.hi.append(hi), self.kind.append(kind), self.color.append(color)
    self.param.append(param)

  def boxes(self) -> Boxes:
    if not self.kind:
      return Boxes.empty()
    return Boxes(np.array(self.lo, np.float64), np.array(self.hi, np.float64),
                 np.array(self.kind, np.int32), np.array(self.color, np.float32),
                 np.array(self.param, np.float32))


def make_box(lo, hi, kind: int, color, param=(0.0, 0.0, 0.0, 0.0)) -> Boxes:
  """One box (for scene additions, e.g. in tests)."""
  out = _BoxList()
  out.add(lo, hi, kind, color, param)
  return out.boxes()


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

  def _textures(self) -> tuple[Tile, Tile, Tile]:
    """The ground/facade noise tiles (built on first use: trajectories do not need them)."""
    if self._tiles is None:
      rng = np.random.default_rng([self.seed, 7002])
      self._tiles = make_tiles(rng)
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
  def ground_tiles(self) -> tuple[Tile, Tile, Tile]:
    """(fine, mid, coarse) tiles of the ground, scaled by the style."""
    self._textures()
    return self._ground_tiles

  @property
  def facade_tile(self) -> Tile:
    """The 16 cm tile scaled by the style, for facades and other box faces."""
    self._textures()
    return self._facade_tile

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
    """The boxes of block (bi, bj): buildings, yard trees, then each side's kerbside objects.

    Every draw takes its range from the style, in the same order whatever the style.
    """
    rng = np.random.default_rng([self.seed, 9103, bi, bj])
    interior = (self.road_x[bi] + BLOCK_INSET_M, self.road_x[bi + 1] - BLOCK_INSET_M,
                self.road_y[bj] + BLOCK_INSET_M, self.road_y[bj + 1] - BLOCK_INSET_M)
    out = _BoxList()
    park = rng.random() < self.style.park_fraction
    district_height = rng.uniform(*self.style.district_height)
    if not park:
      for side in range(4):
        self._add_buildings(out, rng, interior, side, district_height)
    self._add_yard_trees(out, rng, interior, park)
    for side in range(4):
      self._add_kerbside(out, rng, bi, bj, side)
    return out.boxes()

  def _add_buildings(self, out: _BoxList, rng: np.random.Generator, interior, side: int,
                     district_height: float) -> None:
    """A row of buildings along side `side` (south, north, west, east) facing its road."""
    st = self.style
    x0, x1, y0, y1 = interior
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
      out.add(l, h, BUILDING, tuple(float(c) * tone for c in hue),
              (spacing, spacing * rng.uniform(0.35, 0.65), rng.uniform(2.8, 3.6),
               float(rng.random() < st.shop_fraction)))
      pos += width + (0.0 if rng.random() < st.no_gap_fraction else rng.uniform(*st.gap))

  def _add_yard_trees(self, out: _BoxList, rng: np.random.Generator, interior,
                      park: bool) -> None:
    """Trees anywhere in a park, just inside the block edge in a built block's yards."""
    st = self.style
    x0, x1, y0, y1 = interior
    n_trees = int(rng.integers(*st.park_trees) if park else rng.integers(*st.yard_trees))
    for _ in range(n_trees):
      tx, ty = rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2)
      if not park:  # yards: just inside the block edge
        if rng.random() < 0.5:
          ty = y0 + rng.uniform(0.5, 2.5) if rng.random() < 0.5 else y1 - rng.uniform(0.5, 2.5)
        else:
          tx = x0 + rng.uniform(0.5, 2.5) if rng.random() < 0.5 else x1 - rng.uniform(0.5, 2.5)
      self._add_tree(out, rng, tx, ty)

  def _add_kerbside(self, out: _BoxList, rng: np.random.Generator, bi: int, bj: int,
                    side: int) -> None:
    """Poles at the kerb, street trees on the sidewalk and parked cars along one side's road."""
    st = self.style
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
      self._add_upright(out, along_x, pos, c, 0.22, 0.22, rng.uniform(5.0, 8.0), POLE, st.pole)
      pos += rng.uniform(*st.pole_spacing)
    # Street trees on the sidewalk.
    pos = a0 + rng.uniform(0, 15)
    while pos < a1 and rng.random() < st.street_tree_chance:
      c = road_c + sgn * (ROAD_HALF_M + 2.2)
      tx, ty = (pos, c) if along_x else (c, pos)
      self._add_tree(out, rng, tx, ty)
      pos += rng.uniform(*st.street_tree_spacing)
    self._add_parked_cars(out, rng, along_x, road_c, sgn, a0, a1)

  def _add_parked_cars(self, out: _BoxList, rng: np.random.Generator, along_x: bool,
                       road_c: float, sgn: float, a0: float, a1: float) -> None:
    """Cars (body + glazed cabin) in the parking strip, kerb side of the lane edge."""
    pos = a0 + rng.uniform(0, 8)
    while pos < a1 - 5:
      if rng.random() < self.style.parked_car_chance:
        length, width = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.95)
        body_h, height = rng.uniform(0.85, 1.0), rng.uniform(1.4, 1.7)
        c = road_c + sgn * (LANE_EDGE_M + 0.25 + width / 2)
        hue = rng.choice([(190, 30, 30), (30, 60, 150), (220, 220, 225), (35, 35, 38),
                          (150, 155, 160), (200, 170, 40), (40, 110, 60)])
        car_color = tuple(float(v) * rng.uniform(0.8, 1.05) for v in hue)
        centre_pos = pos + length / 2
        self._add_upright(out, along_x, centre_pos, c, length, width, body_h, CAR, car_color)
        cabin = length * rng.uniform(0.5, 0.62)  # param[0] = 1: the glazed cabin
        self._add_upright(out, along_x, centre_pos - rng.choice([-1, 1]) * 0.05 * length, c,
                          cabin, width * 0.88, height, CAR, car_color, z0=body_h,
                          param=(1.0, 0.0, 0.0, 0.0))
        pos += length + rng.uniform(0.8, 3.0)
      else:
        pos += rng.uniform(5, 20)

  @staticmethod
  def _add_upright(out: _BoxList, along_x, pos, c, length, width, height, kind, color, z0=0.0,
                   param=(0.0, 0.0, 0.0, 0.0)):
    """A box centred at `pos` along the road axis and `c` across it, from z0 to height."""
    if along_x:
      out.add((pos - length / 2, c - width / 2, z0), (pos + length / 2, c + width / 2, height),
              kind, color, param)
    else:
      out.add((c - width / 2, pos - length / 2, z0), (c + width / 2, pos + length / 2, height),
              kind, color, param)

  def _add_tree(self, out: _BoxList, rng: np.random.Generator, tx, ty):
    """A trunk box and a canopy box."""
    trunk_h = rng.uniform(2.2, 3.2)
    r = rng.uniform(0.12, 0.2)
    out.add((tx - r, ty - r, 0.0), (tx + r, ty + r, trunk_h), TRUNK, self.style.trunk)
    w = rng.uniform(1.2, 2.2)
    out.add((tx - w, ty - w, trunk_h - 0.3), (tx + w, ty + w, trunk_h + rng.uniform(2.0, 4.0)),
            CANOPY, tuple(float(v) * rng.uniform(0.75, 1.1) for v in self.style.foliage))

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
