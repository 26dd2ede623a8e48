"""NumPy twin of `bevodom_jax.models.refine` (loops, float64), written from its definition:
frame t's window cell q (metres) moves to T q in frame t+1, where frame t+1's map is read with
bilinear weights between the four cell centres around it (zero outside the window)."""

from __future__ import annotations

import math

import numpy as np


def warp_next_frame(maps, xy, cossin, *, grid_min_m, cell_m, crop_x0, crop_y0, halo):
  """maps f[B, X', Y', C] (frame t+1's window), xy / cossin f[B, 2] (T_{t+1<-t}) -> f64 like
  maps: at frame t's cell (i, j), frame t+1's map sampled at T q."""
  maps = np.asarray(maps, np.float64)
  batch, size_x, size_y, channels = maps.shape
  out = np.zeros_like(maps)
  for b in range(batch):
    c, s = float(cossin[b][0]), float(cossin[b][1])
    tx, ty = float(xy[b][0]), float(xy[b][1])
    for i in range(size_x):
      for j in range(size_y):
        x = grid_min_m[0] + (crop_x0 - halo + i + 0.5) * cell_m
        y = grid_min_m[1] + (crop_y0 - halo + j + 0.5) * cell_m
        x2, y2 = c * x - s * y + tx, s * x + c * y + ty
        # Window index of (x2, y2): invert the cell-centre formula above.
        u = (x2 - grid_min_m[0]) / cell_m - 0.5 - (crop_x0 - halo)
        v = (y2 - grid_min_m[1]) / cell_m - 0.5 - (crop_y0 - halo)
        iu, iv = math.floor(u), math.floor(v)
        for a in (iu, iu + 1):
          for e in (iv, iv + 1):
            if 0 <= a < size_x and 0 <= e < size_y:
              weight = (1.0 - abs(u - a)) * (1.0 - abs(v - e))
              out[b, i, j] += weight * maps[b, a, e]
  return out


def compose(xy1, cossin1, xy2, cossin2):
  """T1 T2 of planar poses (x, y, cos, sin) as 3 x 3 matrices; returns (xy f64[B, 2],
  cossin f64[B, 2])."""
  xy_out, cs_out = [], []
  for b in range(len(xy1)):
    mats = []
    for xy, cs in ((xy1[b], cossin1[b]), (xy2[b], cossin2[b])):
      mats.append(np.array([[cs[0], -cs[1], xy[0]], [cs[1], cs[0], xy[1]], [0.0, 0.0, 1.0]]))
    m = mats[0] @ mats[1]
    xy_out.append(m[:2, 2])
    cs_out.append([m[0, 0], m[1, 0]])
  return np.array(xy_out), np.array(cs_out)
