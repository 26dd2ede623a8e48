"""Pose read-out by a weighted rigid fit of the correlation's per-cell flow (not in BEV-ODOM v1).

    corr [B, X, Y, K] --softmax(corr / T)--> expected shift per cell (cells), weight per cell
    crop cell centres p (ego t) + shift -> q (where p's content sits in ego t+1)
    weighted 2-D Procrustes of q ~ R p + t (+ robust re-weighting) -> (x, y, yaw) T_{t+1<-t}

Every cell on the ground moves by the same rigid motion, so once the flow loss has taught the
correlation the per-cell shift, a least-squares fit over the cells reads the motion out with no
parameters to learn; the L1 pose loss still trains the encoder through it (BEV-DWPVO reads its
pose by a weighted Procrustes too, docs/reference.md §5.4). What it measured against the
paper's MLP decoder (`decoder.readout="mlp"`, the default): DESIGN.md, "Learning on CPU".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bevodom_jax import lss

# Keeps the fit defined when no cell carries weight (all-empty BEV): 1e-6 of a single cell.
WEIGHT_EPS = 1e-6
NORM_EPS = 1e-12


def expected_flow(corr: jax.Array, corr_valid: jax.Array | None, max_shift: int,
                  temperature: float, local: int = 0) -> tuple[jax.Array, jax.Array]:
  """Soft-argmax shift of each cell, and the weight of the cell in the fit.

  Args:
    corr: f32[B, X, Y, K], K = (2r + 1)^2, channel (dx + r) (2r + 1) + (dy + r).
    corr_valid: f32[B, X, Y, K] 1 where both cells of the shift pooled frustum points; None: all.
    local: > 0: soft-argmax only over the shifts within `local` cells of the most likely one.
  Returns:
    (flow f32[B, X, Y, 2] expected (dx, dy) in cells, weight f32[B, X, Y]): weight = the
    probability of the peak (with `local`: of the shifts around it) for cells whose every shift
    is valid, else 0 (a partly valid window clips the distribution and biases the soft-argmax
    toward its valid side: measured, DESIGN.md "Learning on CPU").
  """
  r = max_shift
  if corr.shape[-1] != (2 * r + 1) ** 2:
    raise ValueError(f"flow_fit: corr has {corr.shape[-1]} channels, expected (2r + 1)^2 = "
                     f"{(2 * r + 1) ** 2} for r = {r}")
  logits = corr.astype(jnp.float32) / temperature
  probs = jax.nn.softmax(logits, axis=-1)
  shifts = jnp.arange(-r, r + 1, dtype=jnp.float32)
  kx = jnp.repeat(shifts, 2 * r + 1)  # channel -> dx
  ky = jnp.tile(shifts, 2 * r + 1)  # channel -> dy
  if local > 0:
    # Soft-argmax over the (2 local + 1)^2 shifts around the most likely one: a broad
    # distribution no longer pulls the estimate to the window's centre.
    best = jnp.argmax(probs, axis=-1)
    near = ((jnp.abs(kx - kx[best][..., None]) <= local)
            & (jnp.abs(ky - ky[best][..., None]) <= local))
    mass = jnp.sum(jnp.where(near, probs, 0.0), axis=-1)
    probs = jax.nn.softmax(jnp.where(near, logits, -1e9), axis=-1)
    confidence = mass
  else:
    confidence = jnp.max(probs, axis=-1)
  flow = jnp.stack([jnp.sum(probs * kx, -1), jnp.sum(probs * ky, -1)], axis=-1)
  if corr_valid is not None:
    confidence = confidence * jnp.all(corr_valid > 0, axis=-1).astype(jnp.float32)
  return flow, confidence


def fit_planar_motion(p: jax.Array, q: jax.Array, weight: jax.Array) -> jax.Array:
  """Weighted least-squares rigid motion (x, y, yaw) with q ~ R(yaw) p + t.

  Args:
    p, q: f32[B, N, 2] points in ego t and the same points in ego t+1 (metres).
    weight: f32[B, N] >= 0.
  Returns:
    f32[B, 4] (x, y, cos yaw, sin yaw): T_{t+1<-t} of the GT convention (it maps points of
    frame t into frame t+1). Closed form: with centroids mp, mq and centred a, b, the rotation
    R that best maps a to b has angle atan2(sum w (a x b), sum w (a . b)); then t = mq - R mp.
  """
  w = weight.astype(jnp.float32)[..., None]  # [B, N, 1]
  total = jnp.sum(w, axis=1) + WEIGHT_EPS  # [B, 1]
  mp = jnp.sum(w * p, axis=1) / total  # [B, 2]
  mq = jnp.sum(w * q, axis=1) / total
  a = p - mp[:, None]
  b = q - mq[:, None]
  dot = jnp.sum(w[..., 0] * (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]), axis=1)  # [B]
  cross = jnp.sum(w[..., 0] * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]), axis=1)
  norm = jnp.sqrt(dot * dot + cross * cross + NORM_EPS)
  c, s = dot / norm, cross / norm
  tx = mq[:, 0] - (c * mp[:, 0] - s * mp[:, 1])
  ty = mq[:, 1] - (s * mp[:, 0] + c * mp[:, 1])
  return jnp.stack([tx, ty, c, s], axis=-1)


def residual_reweight(p: jax.Array, q: jax.Array, weight: jax.Array, motion: jax.Array,
                      scale_m: float) -> jax.Array:
  """Cauchy re-weighting: weight / (1 + (|q - (R p + t)| / scale_m)^2)."""
  tx, ty, c, s = (motion[:, i, None] for i in range(4))
  res_x = c * p[..., 0] - s * p[..., 1] + tx - q[..., 0]
  res_y = s * p[..., 0] + c * p[..., 1] + ty - q[..., 1]
  return weight / (1.0 + (res_x * res_x + res_y * res_y) / (scale_m * scale_m))


def flow_fit_pose(corr: jax.Array, corr_valid: jax.Array | None, lss_cfg, max_shift: int, *,
                  temperature: float, robust_iters: int, local: int = 0) -> dict:
  """corr f32[B, X, Y, K] (+ corr_valid) -> {"xy": f32[B, 2], "cossin": f32[B, 2]} T_{t+1<-t}.

  `robust_iters` Cauchy re-weightings (scale: one cell) follow the first fit; gradients flow
  through every step into the correlation.
  """
  if corr.shape[1:3] != tuple(lss_cfg.crop_shape):
    raise ValueError(f"flow_fit: corr cells {corr.shape[1:3]} != crop_shape {lss_cfg.crop_shape}")
  batch = corr.shape[0]
  flow, weight = expected_flow(corr, corr_valid, max_shift, temperature, local)
  px, py = lss.crop_cell_centres(lss_cfg)  # [X, Y]
  p = jnp.broadcast_to(jnp.stack([px, py], -1).reshape(1, -1, 2), (batch, px.size, 2))
  q = p + flow.reshape(batch, -1, 2) * lss_cfg.cell_m
  weight = weight.reshape(batch, -1)
  motion = fit_planar_motion(p, q, weight)
  for _ in range(robust_iters):
    motion = fit_planar_motion(p, q, residual_reweight(p, q, weight, motion, lss_cfg.cell_m))
  return {"xy": motion[:, :2], "cossin": motion[:, 2:]}
