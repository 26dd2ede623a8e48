"""NumPy twin of the pose-decoder post-processing (docs/reference.md §5.1; the authors'
model.py:304-322).

trans = tanh(raw) * max_dis; rot = F.normalize(tanh(raw)) (x / max(||x||, 1e-12));
T = [[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]].
"""

from __future__ import annotations

import math

import numpy as np


def postprocess_heads(xy_raw, rot_raw, max_dist_m: float):
  """f[B, 2] raw head outputs -> (xy f64[B, 2], cossin f64[B, 2])."""
  batch = len(xy_raw)
  xy = np.zeros((batch, 2))
  cossin = np.zeros((batch, 2))
  for i in range(batch):
    for k in range(2):
      xy[i, k] = math.tanh(float(xy_raw[i][k])) * max_dist_m
    c = math.tanh(float(rot_raw[i][0]))
    s = math.tanh(float(rot_raw[i][1]))
    norm = max(math.sqrt(c * c + s * s), 1e-12)
    cossin[i] = [c / norm, s / norm]
  return xy, cossin


def pose_matrix(xy, cossin):
  """f64[B, 4, 4] homogeneous T_{t+1<-t} from the decoder outputs."""
  out = []
  for (x, y), (c, s) in zip(xy, cossin):
    out.append([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
  return np.array(out, np.float64)
