"""Pose loss (paper eq. 4 / the authors' `pose_losses.py`, docs/reference.md §5.2) and pose helpers
(jnp).

    L = mean_i |t_pred - t_gt| (2 entries) + alpha * rot,
    rot = mean |R_pred^T R_gt - I_2| (4 entries; "relative", authors' code) or
          mean |R_pred - R_gt|        (4 entries; "absolute", paper eq. 4),

with R = [[c, -s], [s, c]] from (cos, sin) and a (masked) mean over the batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bevodom_jax import config as config_lib
from bevodom_jax import lss

ROTATION_FORMS = ("relative", "absolute")


def _rotation_2d(cos: jax.Array, sin: jax.Array) -> jax.Array:
  """f32[B] each -> f32[B, 2, 2] = [[c, -s], [s, c]]."""
  return jnp.stack([jnp.stack([cos, -sin], -1), jnp.stack([sin, cos], -1)], -2)


def pose_to_3dof(pose: dict) -> jax.Array:
  """{"xy": f32[B, 2], "cossin": f32[B, 2]} -> f32[B, 3] (x, y, yaw), yaw = atan2(sin, cos)."""
  yaw = jnp.arctan2(pose["cossin"][:, 1], pose["cossin"][:, 0])
  return jnp.concatenate([pose["xy"], yaw[:, None]], axis=-1).astype(jnp.float32)


def _masked_mean(values: jax.Array, weights: jax.Array) -> jax.Array:
  return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def pose_loss(pose: dict, target_3dof: jax.Array, loss_cfg: config_lib.LossConfig,
              mask: jax.Array | None = None) -> tuple[jax.Array, dict]:
  """Supervised pose loss.

  Args:
    pose: {"xy": f32[B, 2] metres, "cossin": f32[B, 2]} (T_{t+1<-t}).
    target_3dof: f32[B, 3] GT (x, y, yaw) of T_{t+1<-t}.
    loss_cfg: `LossConfig` (rotation_form, rotation_weight).
    mask: optional bool[B]; False rows (eval padding) are left out of every mean.
  Returns:
    (loss f32[], terms) with terms "loss", "trans_l1", "rot_l1", "trans_err_m" (mean Euclidean
    translation error), "yaw_err_deg" (mean |wrapped yaw error|); all masked batch means.
  """
  if loss_cfg.rotation_form not in ROTATION_FORMS:
    raise ValueError(f"loss.rotation_form: expected one of {ROTATION_FORMS}, "
                     f"got {loss_cfg.rotation_form!r}")
  xy = pose["xy"].astype(jnp.float32)
  cossin = pose["cossin"].astype(jnp.float32)
  target_3dof = target_3dof.astype(jnp.float32)
  batch = xy.shape[0]
  if xy.shape != (batch, 2) or cossin.shape != (batch, 2) or target_3dof.shape != (batch, 3):
    raise ValueError(f"pose_loss: expected xy/cossin [B, 2] and target [B, 3], got "
                     f"{xy.shape}, {cossin.shape}, {target_3dof.shape}")
  weights = jnp.ones((batch,), jnp.float32) if mask is None else mask.astype(jnp.float32)

  trans_diff = xy - target_3dof[:, :2]  # [B, 2]
  trans_l1 = jnp.mean(jnp.abs(trans_diff), axis=-1)  # [B]
  rot_pred = _rotation_2d(cossin[:, 0], cossin[:, 1])  # [B, 2, 2]
  rot_gt = _rotation_2d(jnp.cos(target_3dof[:, 2]), jnp.sin(target_3dof[:, 2]))
  rot_rel = jnp.einsum("bji,bjk->bik", rot_pred, rot_gt)  # R_pred^T R_gt, [B, 2, 2]
  if loss_cfg.rotation_form == "relative":
    rot_l1 = jnp.mean(jnp.abs(rot_rel - jnp.eye(2)), axis=(-2, -1))  # [B]
  else:
    rot_l1 = jnp.mean(jnp.abs(rot_pred - rot_gt), axis=(-2, -1))
  per_example = trans_l1 + loss_cfg.rotation_weight * rot_l1

  trans_err = jnp.sqrt(jnp.sum(trans_diff**2, axis=-1))
  yaw_err = jnp.abs(jnp.arctan2(rot_rel[:, 1, 0], rot_rel[:, 0, 0]))  # angle of R_pred^T R_gt
  loss = _masked_mean(per_example, weights)
  terms = {
      "loss": loss,
      "trans_l1": _masked_mean(trans_l1, weights),
      "rot_l1": _masked_mean(rot_l1, weights),
      "trans_err_m": _masked_mean(trans_err, weights),
      "yaw_err_deg": _masked_mean(jnp.degrees(yaw_err), weights),
  }
  return loss, terms


# ---------------------------------------------------------------------------------------------
# Dense supervision of the correlation volume (DESIGN.md, "Dense correlation supervision").


def flow_targets(rel_3dof: jax.Array, lss_cfg: config_lib.LSSConfig) -> jax.Array:
  """GT shift, in cells, of the content of every crop cell from frame t to frame t+1.

  A static point at the centre p of crop cell (i, j) (ego frame t, x forward, y left) is seen
  from frame t+1 at p' = R(yaw) p + t, with (R, t) = `rel_3dof` the targets' T_{t+1<-t} =
  inv(E_{t+1}) E_t, which maps points of frame t into frame t+1 (driving forward gives t_x < 0
  and static content comes nearer); the shift is (p' - p) / cell. Planar motion: the same for
  every height, so every cell of the ground plane has one.

  Args:
    rel_3dof: f32[B, 3] (x, y, yaw).
    lss_cfg: the crop (crop_x0, crop_y0, crop_shape) and grid (grid_min_m, cell_m).
  Returns:
    f32[B, X, Y, 2] (dx, dy) in cells, X, Y = lss_cfg.crop_shape; the correlation channel that
    matches shift (dx, dy) is (dx + r) (2r + 1) + (dy + r) (`correlation.displacements`).
  """
  cell = lss_cfg.cell_m
  px, py = lss.crop_cell_centres(lss_cfg)  # [X, Y]
  rel = rel_3dof.astype(jnp.float32)
  tx, ty = rel[:, 0, None, None], rel[:, 1, None, None]
  c, s = jnp.cos(rel[:, 2])[:, None, None], jnp.sin(rel[:, 2])[:, None, None]
  qx = c * px - s * py + tx  # R p + t
  qy = s * px + c * py + ty
  return jnp.stack([qx - px, qy - py], axis=-1) / cell  # [B, X, Y, 2]


def flow_soft_target(flow: jax.Array, max_shift: int) -> jax.Array:
  """Bilinear weights f32[B, X, Y, (2r + 1)^2] of each cell's shift over the integer shifts
  (channel (dx + r) (2r + 1) + (dy + r)); they sum to 1 when |dx|, |dy| <= r."""
  r = max_shift
  grid = jnp.arange(-r, r + 1, dtype=jnp.float32)  # [2r + 1]
  wx = jnp.maximum(0.0, 1.0 - jnp.abs(flow[..., 0, None] - grid))  # [B, X, Y, 2r + 1]
  wy = jnp.maximum(0.0, 1.0 - jnp.abs(flow[..., 1, None] - grid))
  weights = wx[..., :, None] * wy[..., None, :]  # [B, X, Y, dx, dy]
  return weights.reshape(*flow.shape[:-1], (2 * r + 1) ** 2)


def flow_weight_at(step: jax.Array, loss_cfg: config_lib.LossConfig) -> jax.Array:
  """The flow-loss weight at `step`: `flow_weight`, ramped linearly to `flow_weight_end` over
  `flow_anneal_steps` when that is > 0."""
  if loss_cfg.flow_anneal_steps <= 0:
    return jnp.float32(loss_cfg.flow_weight)
  frac = jnp.clip(step.astype(jnp.float32) / loss_cfg.flow_anneal_steps, 0.0, 1.0)
  return loss_cfg.flow_weight + (loss_cfg.flow_weight_end - loss_cfg.flow_weight) * frac


def _supervised_cells(corr_valid: jax.Array, rel_3dof: jax.Array, lss_cfg: config_lib.LSSConfig,
                      r: int) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(GT flow f32[B, X, Y, 2], its bilinear target f32[B, X, Y, K], mask f32[B, X, Y]): a cell is
  supervised when its GT shift lies inside the window and every shift with bilinear weight is
  valid (both cells hold frustum points)."""
  flow = flow_targets(rel_3dof, lss_cfg)
  target = flow_soft_target(flow, r)
  inside = jnp.all(jnp.abs(flow) <= r, axis=-1)
  covered = jnp.sum(target * corr_valid, axis=-1) >= 1.0 - 1e-4
  return flow, target, (inside & covered).astype(jnp.float32)


def correlation_flow_loss(corr: jax.Array, corr_valid: jax.Array, rel_3dof: jax.Array,
                          lss_cfg: config_lib.LSSConfig, max_shift: int,
                          loss_cfg: config_lib.LossConfig) -> tuple[jax.Array, dict]:
  """Cross-entropy (+ optional soft-argmax EPE) of the correlation volume against the GT shifts.

  Args:
    corr: f32[B, X, Y, K] the model's correlation volume (aux "corr").
    corr_valid: f32[B, X, Y, K] 1 where both cells of the shift hold features (aux "corr_valid").
    rel_3dof: f32[B, 3] GT motion.
  Returns:
    (loss, terms): loss = mean over supervised cells of CE + flow_epe_weight * EPE; a cell is
    supervised when its GT shift lies inside the window (|dx|, |dy| <= r) and every shift with
    bilinear weight is valid. Terms "flow_ce", "flow_epe_cells" (soft-argmax end-point error),
    "flow_cells" (fraction of cells supervised).
  """
  r = max_shift
  if corr.shape[1:3] != tuple(lss_cfg.crop_shape) or corr.shape[-1] != (2 * r + 1) ** 2:
    raise ValueError(f"correlation_flow_loss: corr {corr.shape} does not match the crop "
                     f"{lss_cfg.crop_shape} and r = {r}")
  flow, target, mask = _supervised_cells(corr_valid, rel_3dof, lss_cfg, r)
  log_p = jax.nn.log_softmax(corr.astype(jnp.float32) / loss_cfg.flow_temperature, axis=-1)
  ce = -jnp.sum(target * log_p, axis=-1)  # [B, X, Y]
  shifts = jnp.arange(-r, r + 1, dtype=jnp.float32)
  kx = jnp.repeat(shifts, 2 * r + 1)  # channel k -> dx
  ky = jnp.tile(shifts, 2 * r + 1)  # channel k -> dy
  p = jnp.exp(log_p)
  if not loss_cfg.flow_epe_weight:  # then only a logged term: no backward pass through it
    p = jax.lax.stop_gradient(p)
  soft = jnp.stack([jnp.sum(p * kx, -1), jnp.sum(p * ky, -1)], axis=-1)  # [B, X, Y, 2]
  epe = jnp.sqrt(jnp.sum((soft - flow) ** 2, axis=-1) + 1e-12)
  count = jnp.maximum(jnp.sum(mask), 1.0)
  ce_mean = jnp.sum(ce * mask) / count
  epe_mean = jnp.sum(epe * mask) / count
  loss = ce_mean + loss_cfg.flow_epe_weight * epe_mean
  terms = {"flow_ce": ce_mean, "flow_epe_cells": epe_mean, "flow_cells": jnp.mean(mask)}
  return loss, terms


def flow_head_loss(flow_pred: jax.Array, corr_valid: jax.Array, rel_3dof: jax.Array,
                   lss_cfg: config_lib.LSSConfig, max_shift: int) -> tuple[jax.Array, dict]:
  """BEV-ODOM2's dense loss: mean end-point error (cells) of the regressed flow.

  Args:
    flow_pred: f32[B, X, Y, 2] the flow head's (dx, dy) per crop cell (aux "flow").
    corr_valid: f32[B, X, Y, K] (aux "corr_valid"); rel_3dof: f32[B, 3] GT motion.
  Returns:
    (loss, terms): loss = mean over the cells that `correlation_flow_loss` supervises of
    |flow_pred - GT| (L2 per cell; BEV-ODOM2 takes every cell: here a cell whose content left
    the window or the frustum has no evidence in the correlation). Terms "flow_head_epe_cells",
    "flow_cells".
  """
  r = max_shift
  if flow_pred.shape[1:] != (*lss_cfg.crop_shape, 2):
    raise ValueError(f"flow_head_loss: flow {flow_pred.shape} does not match the crop "
                     f"{lss_cfg.crop_shape} (expected [B, X, Y, 2])")
  flow, _, mask = _supervised_cells(corr_valid, rel_3dof, lss_cfg, r)
  epe = jnp.sqrt(jnp.sum((flow_pred.astype(jnp.float32) - flow) ** 2, axis=-1) + 1e-12)
  loss = jnp.sum(epe * mask) / jnp.maximum(jnp.sum(mask), 1.0)
  return loss, {"flow_head_epe_cells": loss, "flow_cells": jnp.mean(mask)}
