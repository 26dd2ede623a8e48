"""Camera and BEV geometry: intrinsics, frustum rays, camera -> ego points, BEV cells.

Pure functions; no Flax, no state. Conventions (DESIGN.md): camera x right, y down, z forward; ego /
BEV x forward, y left, z up, yaw CCW about z; pixel (u, v) has its centre at integer coordinates.
Pose and frame math (CAM_TO_EGO, yaw, SE(2)/SE(3), relative motion) lives in `bevodom_jax.poses`;
its SE(2)/SE(3) helpers are re-exported here under their old names.

jnp inputs give float32 jnp outputs. The intrinsics helpers also accept NumPy arrays (host-side
data preparation) and then return NumPy arrays at the input's precision (float64 stays float64,
anything else becomes float32).

Small 3x3 / 4x4 transforms are applied with `precision=HIGHEST`: on GPUs the default float32 matmul
may use TF32 (10-bit mantissa), which would move points across BEV cell borders.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bevodom_jax import poses as _poses
from bevodom_jax.poses import _xp_cast  # the shared NumPy / jnp dispatch
# Re-exported under their old names (tests and callers use `geometry.se3_from_3dof` etc.).
from bevodom_jax.poses import (cossin_to_yaw, relative_pose, se2_matrix, se3_from_3dof,  # noqa: F401
                               se3_inverse, se3_to_3dof, yaw_from_matrix, yaw_to_cossin)
from bevodom_jax.poses import wrap_yaw as yaw_wrap  # noqa: F401  ([-pi, pi))

# `poses.CAM_TO_EGO` as float32 (the model's dtype): maps KITTI camera points (x right, y down,
# z forward) into the ego frame (x forward, y left, z up).
CAM_TO_EGO = _poses.CAM_TO_EGO.astype(np.float32)
CAM_TO_EGO.setflags(write=False)

_HIGHEST = jax.lax.Precision.HIGHEST


def _check_trailing(name: str, x: Any, shape: tuple[int, ...]) -> None:
  if tuple(x.shape[-len(shape):]) != shape or x.ndim < len(shape):
    raise ValueError(f"geometry.{name}: expected an array [..., {', '.join(map(str, shape))}], "
                     f"got shape {tuple(x.shape)}")


# ---------------------------------------------------------------------------------------------
# Intrinsics.


def intrinsics_from_projection(P: Any):
  """Splits a rectified projection matrix `P = K [I | t]` into `(K, t)`.

  Args:
    P: f32[..., 3, 4], e.g. KITTI `P2`; its left 3x3 block must be the (upper-triangular) K.
  Returns:
    K f32[..., 3, 3] and t f32[..., 3] = inv(K) @ P[:, 3], the camera's offset: X_cam = X_ref + t.
  """
  xp, (P,) = _xp_cast(P)
  _check_trailing("intrinsics_from_projection", P, (3, 4))
  K = P[..., :, :3]
  if xp is np:
    lower = np.stack([K[..., 1, 0], K[..., 2, 0], K[..., 2, 1]], -1)
    if np.any(lower != 0) or np.any(K[..., 2, 2] != 1):
      raise ValueError("geometry.intrinsics_from_projection: P[:, :3] is not an intrinsics matrix "
                       "(expected zeros below the diagonal and K[2, 2] = 1), got\n"
                       f"{K}")
  t = xp.linalg.solve(K, P[..., :, 3:])[..., 0]
  return K, t


def resize_intrinsics(K: Any, src_hw: tuple[int, int], dst_hw: tuple[int, int]):
  """K after resizing the image from `src_hw` to `dst_hw` (H, W) (pixel centres at integers).

  u' = (u + 0.5) W'/W - 0.5, so fx' = fx s_x, skew' = skew s_x, cx' = (cx + 0.5) s_x - 0.5; same in v.
  K: f32[..., 3, 3] -> f32[..., 3, 3].
  """
  xp, (K,) = _xp_cast(K)
  _check_trailing("resize_intrinsics", K, (3, 3))
  (src_h, src_w), (dst_h, dst_w) = src_hw, dst_hw
  if min(src_h, src_w, dst_h, dst_w) <= 0:
    raise ValueError(f"geometry.resize_intrinsics: sizes must be positive, got {src_hw} -> {dst_hw}")
  sx, sy = dst_w / src_w, dst_h / src_h
  # Pixel-centre shift: translate by +0.5, scale, translate back.
  A = xp.asarray([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]], K.dtype)
  return xp.matmul(A, K) if xp is np else jnp.matmul(A, K, precision=_HIGHEST)


def crop_intrinsics(K: Any, x0: float, y0: float):
  """K after cropping the image at top-left pixel (x0, y0): u' = u - x0 (negative: padding)."""
  xp, (K,) = _xp_cast(K)
  _check_trailing("crop_intrinsics", K, (3, 3))
  # u' = u - x0 means K' = [[1, 0, -x0], [0, 1, -y0], [0, 0, 1]] K; with K[2] = (0, 0, 1) only
  # cx and cy change.
  shift = xp.asarray([[0.0, 0.0, -x0], [0.0, 0.0, -y0], [0.0, 0.0, 0.0]], K.dtype)
  return K + shift


# ---------------------------------------------------------------------------------------------
# Frustum and points.


def stride_hw(stride: int | tuple[int, int]) -> tuple[int, int]:
  """(row stride, column stride) of a feature map: `s` or `(s_rows, s_cols)` (the compact
  encoder's sub-row lift, `model.encoder.lift_rows`, has a finer row stride)."""
  rows, cols = (stride, stride) if isinstance(stride, int) else tuple(stride)
  if rows <= 0 or cols <= 0:
    raise ValueError(f"feature stride: expected positive (rows, cols), got {stride}")
  return rows, cols


def feature_hw(image_hw: tuple[int, int], stride: int | tuple[int, int]) -> tuple[int, int]:
  """Feature-map size of a 'SAME'-padded network of this stride: (ceil(H / s_r), ceil(W / s_c))."""
  height, width = image_hw
  rows, cols = stride_hw(stride)
  return -(-height // rows), -(-width // cols)


def frustum(image_hw: tuple[int, int], stride: int | tuple[int, int], depth_bins: Any) -> jax.Array:
  """Frustum rays of a feature map: f32[D, h, w, 3] of (u, v, z-depth).

  Feature cell (i, j) looks through its receptive-field centre u = s_c j + (s_c - 1) / 2,
  v = s_r i + (s_r - 1) / 2 (pixel centres at integers; s_r = s_c = stride for an int). h =
  ceil(H / s_r) (the 'SAME' padding of the encoder); when H is not divisible the last row's
  centre may lie up to (s_r - 1) / 2 pixels below the image, where the encoder saw padding.

  Args:
    image_hw: (H, W) of the network input (static).
    stride: feature stride, int or (rows, cols) (static).
    depth_bins: f32[D] z-depths (along the optical axis, not ray length) in metres.
  """
  if min(image_hw) <= 0:
    raise ValueError(f"geometry.frustum: need positive image_hw, got {image_hw}")
  stride_rows, stride_cols = stride_hw(stride)
  depth_bins = jnp.asarray(depth_bins, jnp.float32)
  if depth_bins.ndim != 1:
    raise ValueError(f"geometry.frustum: depth_bins must be f32[D], got shape {depth_bins.shape}")
  h, w = feature_hw(image_hw, stride)
  num_depths = depth_bins.shape[0]
  u = stride_cols * jnp.arange(w, dtype=jnp.float32) + (stride_cols - 1) / 2.0  # [w]
  v = stride_rows * jnp.arange(h, dtype=jnp.float32) + (stride_rows - 1) / 2.0  # [h]
  shape = (num_depths, h, w)
  return jnp.stack([jnp.broadcast_to(u[None, None, :], shape),
                    jnp.broadcast_to(v[None, :, None], shape),
                    jnp.broadcast_to(depth_bins[:, None, None], shape)], axis=-1)  # [D, h, w, 3]


def unproject(uvd: jax.Array, K: jax.Array) -> jax.Array:
  """Pixel + z-depth -> camera point: X_cam = d inv(K) (u, v, 1).

  Uses the closed-form inverse of a pinhole K (upper triangular, K[2] = (0, 0, 1)), so z_cam = d
  exactly. uvd: f32[..., 3]; K: f32[3, 3] or f32[B, 3, 3] (B leading; broadcast as K[b] over the
  rest) -> f32[..., 3] (with B prepended when K is batched and uvd is not).
  """
  uvd = jnp.asarray(uvd, jnp.float32)
  K = jnp.asarray(K, jnp.float32)
  _check_trailing("unproject", uvd, (3,))
  _check_trailing("unproject", K, (3, 3))
  # Give K's batch dims trailing singleton axes to broadcast over uvd's point axes.
  expand = (slice(None),) * (K.ndim - 2) + (None,) * (uvd.ndim - 1)
  fx, fy = K[..., 0, 0][expand], K[..., 1, 1][expand]
  skew, cx, cy = K[..., 0, 1][expand], K[..., 0, 2][expand], K[..., 1, 2][expand]
  u, v, d = uvd[..., 0], uvd[..., 1], uvd[..., 2]
  y_n = (v - cy) / fy
  x_n = (u - cx - skew * y_n) / fx
  return jnp.stack([x_n * d, y_n * d, jnp.broadcast_to(d, x_n.shape)], axis=-1)


def transform_points(T: jax.Array, points: jax.Array) -> jax.Array:
  """Applies rigid/affine `T` f32[B, 4, 4] (or [4, 4]) to points f32[B, ..., 3] (or [..., 3])."""
  T = jnp.asarray(T, jnp.float32)
  points = jnp.asarray(points, jnp.float32)
  _check_trailing("transform_points", T, (4, 4))
  _check_trailing("transform_points", points, (3,))
  if T.ndim == 2:
    return jnp.einsum("ij,...j->...i", T[:3, :3], points, precision=_HIGHEST) + T[:3, 3]
  if T.ndim != 3 or points.shape[0] != T.shape[0]:
    raise ValueError(f"geometry.transform_points: batched T [B, 4, 4] needs points [B, ..., 3], "
                     f"got {T.shape} and {points.shape}")
  expand = (slice(None),) + (None,) * (points.ndim - 2)
  rotated = jnp.einsum("bij,b...j->b...i", T[:, :3, :3], points, precision=_HIGHEST)
  return rotated + T[:, :3, 3][expand]


def frustum_points_ego(frustum_uvd: jax.Array, K: jax.Array, cam_to_ego: jax.Array) -> jax.Array:
  """Frustum (u, v, d) -> ego points: X_ego = cam_to_ego (d inv(K) (u, v, 1)).

  Args:
    frustum_uvd: f32[D, h, w, 3] from `frustum` (any leading shape works).
    K: f32[3, 3] or f32[B, 3, 3].
    cam_to_ego: f32[4, 4] or f32[B, 4, 4] (batched exactly when K is).
  Returns:
    f32[D, h, w, 3], or f32[B, D, h, w, 3] when batched.
  """
  K = jnp.asarray(K, jnp.float32)
  cam_to_ego = jnp.asarray(cam_to_ego, jnp.float32)
  if (K.ndim == 3) != (cam_to_ego.ndim == 3) or (K.ndim == 3 and K.shape[0] != cam_to_ego.shape[0]):
    raise ValueError(f"geometry.frustum_points_ego: K {K.shape} and cam_to_ego {cam_to_ego.shape} "
                     "must both be single ([3, 3], [4, 4]) or both batched with the same B")
  return transform_points(cam_to_ego, unproject(frustum_uvd, K))


def bev_cell_index(xy: jax.Array, grid_min: tuple[float, float], cell: float,
                   grid_shape: tuple[int, int]):
  """BEV cell of ego points by floor: ix = floor((x - grid_min_x) / cell), same for y.

  Cell (ix, iy) covers [gx + ix cell, gx + (ix + 1) cell) x [gy + iy cell, ...). Evaluated as
  floor(x * (1 / cell) + (-gx / cell)) with both constants computed in double precision (Python
  floats) and the rest in float32: exact for points exactly on a border whenever 1 / cell is a
  short binary fraction (0.8 -> 1.25, 0.4, 0.2), e.g. the paper's depth planes x = 4, 8, ... m,
  which lie on x borders. (Plain float32 `(x - gx) / cell` puts some of them one cell low.) A
  point within float32 rounding of a border may otherwise land on either side.

  Args:
    xy: f32[..., 2] (extra trailing coordinates, e.g. z, are ignored).
  Returns:
    (ix i32[...], iy i32[...], valid bool[...]) with valid = both indices inside grid_shape. The
    indices are not clipped.
  """
  xy = jnp.asarray(xy, jnp.float32)
  if xy.shape[-1] < 2:
    raise ValueError(f"geometry.bev_cell_index: expected points [..., 2+], got {xy.shape}")
  inv_cell = 1.0 / cell
  x_cells = jnp.floor(xy[..., 0] * inv_cell + (-grid_min[0] / cell))
  y_cells = jnp.floor(xy[..., 1] * inv_cell + (-grid_min[1] / cell))
  # Compare in float before the int cast so far-away points cannot overflow into the grid.
  valid = ((x_cells >= 0) & (x_cells < grid_shape[0]) & (y_cells >= 0) & (y_cells < grid_shape[1]))
  big = float(2 ** 30)
  ix = jnp.clip(x_cells, -big, big).astype(jnp.int32)
  iy = jnp.clip(y_cells, -big, big).astype(jnp.int32)
  return ix, iy, valid  # NaN compares False, so NaN points are invalid
