"""NumPy twin of deformable conv v1 (mmcv `deform_conv2d`, 1 offset group, stride 1), loops.

Written from the mmcv semantics: tap (a, b) of output (i, j) reads the input at
p = (i + (a - k//2) d + dy, j + (b - k//2) d + dx) by bilinear interpolation in which a corner
outside the map reads 0; offset channel 2 (a k + b) is dy, 2 (a k + b) + 1 is dx.
"""

from __future__ import annotations

import math

import numpy as np


def _bilinear(image, y, x):
  """image f[h, w, C] at real (y, x); out-of-map corners read 0."""
  height, width, channels = image.shape
  y_low = math.floor(y)
  x_low = math.floor(x)
  value = np.zeros(channels)
  for yy in (y_low, y_low + 1):
    for xx in (x_low, x_low + 1):
      if 0 <= yy < height and 0 <= xx < width:
        weight = (1 - abs(y - yy)) * (1 - abs(x - xx))
        value += weight * image[yy, xx]
  return value


def deform_conv(x, offsets, kernel, groups: int, dilation: int = 1):
  """x f[B, h, w, Cin], offsets f[B, h, w, 2 k k], kernel f[k, k, Cin/G, Cout] -> f64[B,h,w,Cout].

  Output channel o uses input channels of group o // (Cout / G).
  """
  x = np.asarray(x, np.float64)
  offsets = np.asarray(offsets, np.float64)
  kernel = np.asarray(kernel, np.float64)
  batch, height, width, in_channels = x.shape
  k = kernel.shape[0]
  out_channels = kernel.shape[3]
  in_per_group = in_channels // groups
  out_per_group = out_channels // groups
  out = np.zeros((batch, height, width, out_channels))
  for n in range(batch):
    for i in range(height):
      for j in range(width):
        for a in range(k):
          for b in range(k):
            tap = a * k + b
            y = i + (a - k // 2) * dilation + offsets[n, i, j, 2 * tap]
            xpos = j + (b - k // 2) * dilation + offsets[n, i, j, 2 * tap + 1]
            sample = _bilinear(x[n], y, xpos)  # [Cin]
            for o in range(out_channels):
              g = o // out_per_group
              for c in range(in_per_group):
                out[n, i, j, o] += kernel[a, b, c, o] * sample[g * in_per_group + c]
  return out
