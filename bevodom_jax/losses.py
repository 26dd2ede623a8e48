"""Pose loss (paper eq. 5 / the authors' `pose_losses.py`, R§5.2) and pose helpers (jnp).

    L = mean_i |t_pred - t_gt| (2 entries) + alpha * rot,
    rot = mean |R_pred^T R_gt - I_2| (4 entries; "relative", authors' code) or
          mean |R_pred - R_gt|        (4 entries; "absolute", paper eq. 5),

with R = [[c, -s], [s, c]] from (cos, sin) and a (masked) mean over the batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bevodom_jax import config as config_lib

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
