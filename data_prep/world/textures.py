"""Ground and facade textures: tileable multi-octave noise with mip levels, sampled in metres.

Three tiles (`make_tiles`): 2 cm texels (20 m period: grain, aggregate stones, stains, cracks),
16 cm (164 m: large-scale noise, stains, sharp-edged repair patches, cracks) and 1.6 m; their
periods are not commensurate and their axes are rotated, so no repeat is visible. `Tile.sample`
reads them with `cv2.remap` at a mip level chosen by the caller from the pixel footprint.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np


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
class Tile:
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

def make_tiles(rng: np.random.Generator) -> tuple[Tile, Tile, Tile]:
  """The (fine, mid, coarse) tiles of the world, drawn from `rng`."""
  # 2 cm texels (20 m period): grain, aggregate stones, stains, cracks.
  fine = (0.8 * _pink_noise(rng, 1024, 0.9)
          + 0.7 * np.sign(rng.standard_normal((1024, 1024))) * (rng.random((1024, 1024)) < 0.06)
          + 0.9 * _blobs(rng, 1024, 2500, (1, 3), blur=False)
          + 0.5 * _blobs(rng, 1024, 120, (3, 14))
          + _cracks(rng, 1024, 40, -2.0))
  # 16 cm texels (164 m period): large-scale noise, stains, repair patches with sharp edges.
  mid = (_pink_noise(rng, 1024, 1.1) + 1.2 * _blobs(rng, 1024, 160, (3, 25))
         + _patches(rng, 1024, 90, (5, 30), 0.9) + _cracks(rng, 1024, 25, -1.5))
  fine = Tile(_mip_pyramid(fine, 10), texel_m=0.02, angle=0.3)
  mid = Tile(_mip_pyramid(mid, 8), texel_m=0.16, angle=-0.55)
  coarse = Tile(_mip_pyramid(_pink_noise(rng, 512, 1.3), 4), texel_m=1.6, angle=0.9)
  return fine, mid, coarse
