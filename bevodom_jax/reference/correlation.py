"""NumPy twin of `bevodom_jax.correlation`: loops over shifts and cells, written from the spec only.

Never imports the jnp code.
"""

from __future__ import annotations

import numpy as np


def local_correlation_loops(f1, f2, max_shift):
  """f64[B, X, Y, (2r+1)^2] with one loop per (b, x, y, dx, dy); for small maps."""
  f1 = np.asarray(f1, np.float64)
  f2 = np.asarray(f2, np.float64)
  batch, num_x, num_y, _ = f1.shape
  side = 2 * max_shift + 1
  out = np.zeros((batch, num_x, num_y, side * side))
  for b in range(batch):
    for x in range(num_x):
      for y in range(num_y):
        for dx in range(-max_shift, max_shift + 1):
          for dy in range(-max_shift, max_shift + 1):
            x2, y2 = x + dx, y + dy
            if 0 <= x2 < num_x and 0 <= y2 < num_y:
              k = (dx + max_shift) * side + dy + max_shift
              out[b, x, y, k] = np.dot(f1[b, x, y], f2[b, x2, y2])
  return out


def local_correlation(f1, f2, max_shift):
  """Same as `local_correlation_loops`, with the y loop as a slice over the rows that stay inside."""
  f1 = np.asarray(f1, np.float64)
  f2 = np.asarray(f2, np.float64)
  batch, num_x, num_y, _ = f1.shape
  side = 2 * max_shift + 1
  out = np.zeros((batch, num_x, num_y, side * side))
  for dx in range(-max_shift, max_shift + 1):
    for dy in range(-max_shift, max_shift + 1):
      k = (dx + max_shift) * side + dy + max_shift
      y_lo, y_hi = max(0, -dy), min(num_y, num_y - dy)  # y with 0 <= y + dy < Y
      if y_lo >= y_hi:
        continue
      for x in range(num_x):
        x2 = x + dx
        if 0 <= x2 < num_x:
          out[:, x, y_lo:y_hi, k] = np.sum(f1[:, x, y_lo:y_hi] * f2[:, x2, y_lo + dy:y_hi + dy], -1)
  return out


def halo_correlation(f1, f2, max_shift):
  """f64[B, X, Y, K] of maps [B, X + 2r, Y + 2r, C]: centre cells against the halo-extended f2."""
  f1 = np.asarray(f1, np.float64)
  f2 = np.asarray(f2, np.float64)
  r = max_shift
  batch, num_xh, num_yh, _ = f1.shape
  num_x, num_y = num_xh - 2 * r, num_yh - 2 * r
  side = 2 * r + 1
  out = np.zeros((batch, num_x, num_y, side * side))
  for dx in range(-r, r + 1):
    for dy in range(-r, r + 1):
      k = (dx + r) * side + dy + r
      for x in range(num_x):
        centre = f1[:, x + r, r:r + num_y]
        shifted = f2[:, x + r + dx, r + dy:r + dy + num_y]
        out[:, x, :, k] = np.sum(centre * shifted, -1)
  return out
