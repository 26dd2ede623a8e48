"""Styles: named looks of the world (palettes, texture scales, densities, road markings).

Held-out looks check that a model is not tuned to one look: `default`, `suburb`, `industrial`
(`STYLES`). A style changes the images only; the road grid and the trajectories (poses) are the
same for the same seed.
"""

from __future__ import annotations

import dataclasses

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
