"""NumPy twin of `bevodom_jax.train.losses` (loops, float64), written from the definitions in
docs/reference.md §5.2."""

from __future__ import annotations

import math

import numpy as np


def pose_loss(xy, cossin, target_3dof, rotation_form: str, rotation_weight: float, mask=None):
  """Returns (loss, terms) like `bevodom_jax.train.losses.pose_loss`, one example at a time."""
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


def flow_targets(rel_3dof, grid_min, cell, crop_x0, crop_y0, crop_shape):
  """GT shift (cells) of every crop cell's centre, one cell at a time: f64[B, X, Y, 2].

  The static point at the cell centre p (frame t) is at q = T_{t+1<-t} p = R(yaw) p + t in
  frame t+1, (x, y, yaw) = rel_3dof = T_{t+1<-t}."""
  rel_3dof = np.asarray(rel_3dof, np.float64)
  num_x, num_y = crop_shape
  out = np.zeros((rel_3dof.shape[0], num_x, num_y, 2))
  for b in range(rel_3dof.shape[0]):
    tx, ty, yaw = rel_3dof[b]
    c, s = math.cos(yaw), math.sin(yaw)
    for i in range(num_x):
      for j in range(num_y):
        px = grid_min[0] + (crop_x0 + i + 0.5) * cell
        py = grid_min[1] + (crop_y0 + j + 0.5) * cell
        qx = px * c - py * s + tx
        qy = px * s + py * c + ty
        out[b, i, j] = ((qx - px) / cell, (qy - py) / cell)
  return out


def _supervised_weights(fx: float, fy: float, valid_cell, r: int):
  """The bilinear weights of shift (fx, fy) over the (2r + 1)^2 shifts (dx outer, dy inner), or
  None when the cell is not supervised: the shift leaves the window, or a shift with weight is
  not valid in `valid_cell` [(2r + 1)^2]."""
  if abs(fx) > r or abs(fy) > r:
    return None
  weights = [max(0.0, 1 - abs(fx - dx)) * max(0.0, 1 - abs(fy - dy))
             for dx in range(-r, r + 1) for dy in range(-r, r + 1)]
  if sum(w * valid_cell[k] for k, w in enumerate(weights)) < 1 - 1e-4:
    return None
  return weights


def correlation_flow_loss(corr, corr_valid, flow, max_shift, temperature, epe_weight):
  """Masked mean over cells of CE(softmax(corr / T), bilinear target) + epe_weight * EPE of the
  soft-argmax; returns (loss, {"flow_ce", "flow_epe_cells", "flow_cells"})."""
  corr = np.asarray(corr, np.float64)
  corr_valid = np.asarray(corr_valid, np.float64)
  flow = np.asarray(flow, np.float64)
  r = max_shift
  shifts = [(dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1)]
  batch, num_x, num_y, _ = corr.shape
  ce_sum = epe_sum = 0.0
  cells = 0
  for b in range(batch):
    for i in range(num_x):
      for j in range(num_y):
        fx, fy = flow[b, i, j]
        weights = _supervised_weights(fx, fy, corr_valid[b, i, j], r)
        if weights is None:
          continue
        logits = [corr[b, i, j, k] / temperature for k in range(len(shifts))]
        top = max(logits)
        log_z = top + math.log(sum(math.exp(v - top) for v in logits))
        probs = [math.exp(v - log_z) for v in logits]
        ce_sum += -sum(w * (v - log_z) for w, v in zip(weights, logits))
        sx = sum(p * dx for p, (dx, _) in zip(probs, shifts))
        sy = sum(p * dy for p, (_, dy) in zip(probs, shifts))
        epe_sum += math.hypot(sx - fx, sy - fy)
        cells += 1
  count = max(cells, 1)
  ce, epe = ce_sum / count, epe_sum / count
  return ce + epe_weight * epe, {"flow_ce": ce, "flow_epe_cells": epe,
                                 "flow_cells": cells / (batch * num_x * num_y)}


def flow_head_loss(flow_pred, corr_valid, flow, max_shift):
  """Mean over the cells `correlation_flow_loss` supervises (GT shift inside the window, every
  shift with bilinear weight valid) of the Euclidean distance between predicted and GT shift;
  returns (loss, {"flow_head_epe_cells", "flow_cells"})."""
  flow_pred = np.asarray(flow_pred, np.float64)
  corr_valid = np.asarray(corr_valid, np.float64)
  flow = np.asarray(flow, np.float64)
  batch, num_x, num_y, _ = flow.shape
  total, cells = 0.0, 0
  for b in range(batch):
    for i in range(num_x):
      for j in range(num_y):
        fx, fy = flow[b, i, j]
        if _supervised_weights(fx, fy, corr_valid[b, i, j], max_shift) is None:
          continue
        total += math.hypot(flow_pred[b, i, j, 0] - fx, flow_pred[b, i, j, 1] - fy)
        cells += 1
  loss = total / max(cells, 1)
  return loss, {"flow_head_epe_cells": loss, "flow_cells": cells / (batch * num_x * num_y)}


def flow_fit_pose(corr, corr_valid, centres_xy, cell_m: float, max_shift: int,
                  temperature: float, robust_iters: int, local: int = 0):
  """Twin of `models.flow_fit.flow_fit_pose`, one example and one cell at a time; the rigid fit
  by the SVD form (Kabsch) instead of the closed 2-D angle.

  corr, corr_valid: [B, X, Y, K]; centres_xy: [X, Y, 2] crop cell centres (metres).
  Returns [B, 4] (x, y, cos yaw, sin yaw) of T_{t+1<-t}, with q ~ R p + t.
  """
  corr = np.asarray(corr, np.float64)
  valid = np.ones_like(corr) if corr_valid is None else np.asarray(corr_valid, np.float64)
  r = max_shift
  shifts = [(dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1)]
  batch, num_x, num_y, _ = corr.shape
  out = np.zeros((batch, 4))
  for b in range(batch):
    ps, qs, ws = [], [], []
    for i in range(num_x):
      for j in range(num_y):
        if any(valid[b, i, j, k] <= 0 for k in range(len(shifts))):
          continue  # weight 0: only cells whose every shift is valid
        top = max(corr[b, i, j, k] / temperature for k in range(len(shifts)))
        e = [math.exp(corr[b, i, j, k] / temperature - top) for k in range(len(shifts))]
        z = sum(e)
        if local > 0:
          best = max(range(len(shifts)), key=lambda k: e[k])
          near = [k for k in range(len(shifts))
                  if abs(shifts[k][0] - shifts[best][0]) <= local
                  and abs(shifts[k][1] - shifts[best][1]) <= local]
          confidence = sum(e[k] for k in near) / z
        else:
          near = list(range(len(shifts)))
          confidence = max(e) / z
        zn = sum(e[k] for k in near)
        fx = sum(e[k] / zn * shifts[k][0] for k in near)
        fy = sum(e[k] / zn * shifts[k][1] for k in near)
        p = np.array(centres_xy[i, j], np.float64)
        ps.append(p)
        qs.append(p + cell_m * np.array([fx, fy]))
        ws.append(confidence)
    ps, qs, ws = np.array(ps), np.array(qs), np.array(ws)
    weights = ws.copy()
    for it in range(robust_iters + 1):
      mp = (weights[:, None] * ps).sum(0) / weights.sum()
      mq = (weights[:, None] * qs).sum(0) / weights.sum()
      h = sum(weights[n] * np.outer(ps[n] - mp, qs[n] - mq) for n in range(len(ws)))
      u, _, vt = np.linalg.svd(h)
      rot = vt.T @ np.diag([1.0, np.linalg.det(vt.T @ u.T)]) @ u.T  # q - mq ~ R (p - mp)
      t = mq - rot @ mp
      if it < robust_iters:
        res = np.array([np.linalg.norm(rot @ ps[n] + t - qs[n]) for n in range(len(ws))])
        weights = ws / (1.0 + (res / cell_m) ** 2)
    out[b] = [t[0], t[1], rot[0, 0], rot[1, 0]]
  return out
