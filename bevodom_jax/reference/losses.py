"""NumPy twin of `bevodom_jax.losses` (loops, float64), written from the definitions in R§5.2."""

from __future__ import annotations

import math

import numpy as np


def pose_loss(xy, cossin, target_3dof, rotation_form: str, rotation_weight: float, mask=None):
  """Returns (loss, terms) like `bevodom_jax.losses.pose_loss`, one example at a time."""
  xy = np.asarray(xy, np.float64)
  cossin = np.asarray(cossin, np.float64)
  target_3dof = np.asarray(target_3dof, np.float64)
  batch = xy.shape[0]
  keep = [True] * batch if mask is None else [bool(m) for m in mask]
  sums = {"loss": 0.0, "trans_l1": 0.0, "rot_l1": 0.0, "trans_err_m": 0.0, "yaw_err_deg": 0.0}
  count = 0
  for i in range(batch):
    if not keep[i]:
      continue
    count += 1
    trans = (abs(xy[i, 0] - target_3dof[i, 0]) + abs(xy[i, 1] - target_3dof[i, 1])) / 2.0
    c, s = cossin[i]
    yaw = target_3dof[i, 2]
    r_pred = [[c, -s], [s, c]]
    r_gt = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    # R_pred^T R_gt, entry (a, b) = sum_k R_pred[k][a] R_gt[k][b].
    r_rel = [[sum(r_pred[k][a] * r_gt[k][b] for k in range(2)) for b in range(2)]
             for a in range(2)]
    rot = 0.0
    for a in range(2):
      for b in range(2):
        if rotation_form == "relative":
          rot += abs(r_rel[a][b] - (1.0 if a == b else 0.0))
        elif rotation_form == "absolute":
          rot += abs(r_pred[a][b] - r_gt[a][b])
        else:
          raise ValueError(rotation_form)
    rot /= 4.0
    # Wrapped yaw error: difference of the angles, brought into (-pi, pi].
    diff = yaw - math.atan2(s, c)
    while diff > math.pi:
      diff -= 2 * math.pi
    while diff <= -math.pi:
      diff += 2 * math.pi
    sums["loss"] += trans + rotation_weight * rot
    sums["trans_l1"] += trans
    sums["rot_l1"] += rot
    sums["trans_err_m"] += math.hypot(xy[i, 0] - target_3dof[i, 0], xy[i, 1] - target_3dof[i, 1])
    sums["yaw_err_deg"] += abs(diff) * 180.0 / math.pi
  terms = {k: v / max(count, 1) for k, v in sums.items()}
  return terms["loss"], terms


def pose_to_3dof(xy, cossin):
  """(x, y, atan2(sin, cos)) per row, f64[B, 3]."""
  out = np.zeros((len(xy), 3))
  for i in range(len(xy)):
    out[i] = [xy[i][0], xy[i][1], math.atan2(cossin[i][1], cossin[i][0])]
  return out
