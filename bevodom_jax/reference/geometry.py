"""NumPy/Python twin of `bevodom_jax.geometry`: explicit loops, float64, written from the spec only.

Used by the parity tests; never imports the jnp code.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np


def strides(stride):
  """(rows, cols) of an int stride or a (rows, cols) pair."""
  if isinstance(stride, int):
    return stride, stride
  return stride[0], stride[1]


def feature_hw(image_hw, stride):
  rows, cols = strides(stride)
  return math.ceil(image_hw[0] / rows), math.ceil(image_hw[1] / cols)


def cell_centre(i, j, stride):
  """(u, v) pixel centre that feature cell (row i, column j) looks through."""
  rows, cols = strides(stride)
  return cols * j + (cols - 1) / 2.0, rows * i + (rows - 1) / 2.0


def frustum(image_hw, stride, depth_bins):
  """f64[D, h, w, 3] of (u, v, d), (u, v) = cell_centre(i, j, stride), one loop per entry."""
  h, w = feature_hw(image_hw, stride)
  depth_bins = [float(d) for d in np.asarray(depth_bins).ravel()]
  out = np.zeros((len(depth_bins), h, w, 3))
  for k, depth in enumerate(depth_bins):
    for i in range(h):
      for j in range(w):
        out[k, i, j] = (*cell_centre(i, j, stride), depth)
  return out


def unproject_point(u, v, depth, K):
  """Camera point d * inv(K) @ (u, v, 1) with a general matrix inverse."""
  K_inv = np.linalg.inv(np.asarray(K, np.float64))
  return depth * (K_inv @ np.array([u, v, 1.0]))


def camera_to_ego_point(point_cam, cam_to_ego):
  T = np.asarray(cam_to_ego, np.float64)
  return (T @ np.append(point_cam, 1.0))[:3]


def frustum_points_ego(frustum_uvd, K, cam_to_ego):
  """f64[..., 3] ego points of f[..., 3] (u, v, d) for one camera, point by point."""
  frustum_uvd = np.asarray(frustum_uvd, np.float64)
  flat = frustum_uvd.reshape(-1, 3)
  K_inv = np.linalg.inv(np.asarray(K, np.float64))
  T = np.asarray(cam_to_ego, np.float64)
  out = np.zeros_like(flat)
  for n, (u, v, depth) in enumerate(flat):
    point_cam = depth * (K_inv @ np.array([u, v, 1.0]))
    out[n] = (T @ np.append(point_cam, 1.0))[:3]
  return out.reshape(frustum_uvd.shape)


def _cells(value, origin, cell):
  """floor((value - origin) / cell); exact rational arithmetic near a border.

  `origin` and `cell` are taken as the decimals they print as (config values), `value` as the
  exact binary number it holds.
  """
  ratio = (value - origin) / cell
  if abs(ratio - round(ratio)) > 1e-9:
    return math.floor(ratio)
  exact = (Fraction(value) - Fraction(repr(origin))) / Fraction(repr(cell))
  return math.floor(exact)


def cell_index(x, y, grid_min, cell, grid_shape):
  """(ix, iy, valid) of one point: floor of the distance from grid_min in cells."""
  ix = _cells(float(x), float(grid_min[0]), float(cell))
  iy = _cells(float(y), float(grid_min[1]), float(cell))
  valid = 0 <= ix < grid_shape[0] and 0 <= iy < grid_shape[1]
  return ix, iy, valid


def _gap(value, origin, cell):
  """Distance (metres) to the nearest border line; exactly 0 only for an exact tie."""
  ratio = (value - origin) / cell
  if abs(ratio - round(ratio)) > 1e-9:
    return cell * abs(ratio - round(ratio))
  exact = (Fraction(value) - Fraction(repr(origin))) / Fraction(repr(cell))
  return float(abs(exact - round(exact)) * Fraction(repr(cell)))


def border_distance(x, y, grid_min, cell):
  """(dx, dy): distance in metres from x (resp. y) to the nearest cell border; 0 for exact ties."""
  return (_gap(float(x), float(grid_min[0]), float(cell)),
          _gap(float(y), float(grid_min[1]), float(cell)))


def projection(point_cam, K):
  """(u, v, z) of a camera point: pinhole projection."""
  p = np.asarray(K, np.float64) @ np.asarray(point_cam, np.float64)
  return p[0] / p[2], p[1] / p[2], p[2]


def se2_matrix(x, y, yaw):
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se3_from_3dof(x, y, yaw):
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def relative_pose(E_t, E_t1):
  """inv(E_{t+1}) @ E_t with a general matrix inverse."""
  return np.linalg.inv(np.asarray(E_t1, np.float64)) @ np.asarray(E_t, np.float64)
