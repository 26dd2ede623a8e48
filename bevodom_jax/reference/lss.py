"""NumPy/Python twin of `bevodom_jax.lss`: per-point loops, float64, written from the spec only.

Never imports the jnp code.
"""

from __future__ import annotations

import math

import numpy as np

from bevodom_jax.reference import geometry as ref_geometry


def voxel_pool(points, features, grid_min, cell_size, grid_shape, z_range):
  """f64[X, Y, C]: each point's features added to its cell, one point at a time."""
  points = np.asarray(points, np.float64)
  features = np.asarray(features, np.float64)
  out = np.zeros((grid_shape[0], grid_shape[1], features.shape[1]))
  for n in range(points.shape[0]):
    x, y, z = points[n]
    if not z_range[0] <= z < z_range[1]:
      continue
    ix, iy, valid = ref_geometry.cell_index(x, y, grid_min, cell_size, grid_shape)
    if valid:
      out[ix, iy] += features[n]
  return out


def depth_bins(lss_cfg):
  if lss_cfg.depth_spacing == "log":  # D depths, each the previous one times the same ratio
    num = lss_cfg.depth_log_bins
    ratio = (lss_cfg.depth_max_m / lss_cfg.depth_min_m) ** (1.0 / (num - 1))
    return np.array([lss_cfg.depth_min_m * ratio ** k for k in range(num)])
  num = int(round((lss_cfg.depth_max_m - lss_cfg.depth_min_m) / lss_cfg.depth_step_m))
  return np.array([lss_cfg.depth_min_m + k * lss_cfg.depth_step_m for k in range(num)])


def lift_splat(depth_probs, context, K, cam_to_ego, image_hw, stride, lss_cfg, halo=0):
  """f64[B, X_c + 2 halo, Y_c + 2 halo, C] by a loop over images, depth bins and feature cells.

  Also returns the smallest non-zero distance (metres) of any point to a cell border or a z bound
  (exact x / y ties, distance 0, excluded: both implementations resolve them exactly; z ties
  count), so that tests can make sure no point sits within float32 rounding of a border.
  """
  depth_probs = np.asarray(depth_probs, np.float64)
  context = np.asarray(context, np.float64)
  batch, h, w, num_depths = depth_probs.shape
  assert (h, w) == ref_geometry.feature_hw(image_hw, stride)
  bins = depth_bins(lss_cfg)
  assert len(bins) == num_depths
  win_x0, win_y0 = lss_cfg.crop_x0 - halo, lss_cfg.crop_y0 - halo
  win_x, win_y = lss_cfg.crop_shape[0] + 2 * halo, lss_cfg.crop_shape[1] + 2 * halo
  z_lo, z_hi = lss_cfg.z_range_m
  out = np.zeros((batch, win_x, win_y, context.shape[-1]))
  closest = math.inf
  for b in range(batch):
    K_inv = np.linalg.inv(np.asarray(K[b], np.float64))
    T = np.asarray(cam_to_ego[b], np.float64)
    for d in range(num_depths):
      for i in range(h):
        for j in range(w):
          u, v = ref_geometry.cell_centre(i, j, stride)
          point_cam = bins[d] * (K_inv @ np.array([u, v, 1.0]))
          x, y, z = (T @ np.append(point_cam, 1.0))[:3]
          gaps = [g for g in ref_geometry.border_distance(x, y, lss_cfg.grid_min_m, lss_cfg.cell_m)
                  if g > 0]
          closest = min(closest, *gaps, abs(z - z_lo), abs(z - z_hi))
          if not z_lo <= z < z_hi:
            continue
          ix, iy, valid = ref_geometry.cell_index(x, y, lss_cfg.grid_min_m, lss_cfg.cell_m,
                                                  lss_cfg.grid_shape)
          if not valid:
            continue
          lx, ly = ix - win_x0, iy - win_y0
          if 0 <= lx < win_x and 0 <= ly < win_y:
            out[b, lx, ly] += depth_probs[b, i, j, d] * context[b, i, j]
  return out, closest


def ground_depth_prior(K, cam_to_ego, image_hw, stride, lss_cfg):
  """f64[h, w, D] log-prior of one camera, cell by cell (LSSConfig.depth_prior == "ground").

  The ray of cell (i, j) is followed from the camera centre (z-depth 0) to z-depth 1 in ego
  coordinates; where its ego z falls, the depth at which it reaches `ground_z_m` is solved for.
  """
  h, w = ref_geometry.feature_hw(image_hw, stride)
  bins = depth_bins(lss_cfg)
  out = np.zeros((h, w, len(bins)))
  for i in range(h):
    for j in range(w):
      u, v = ref_geometry.cell_centre(i, j, stride)
      start = ref_geometry.camera_to_ego_point(ref_geometry.unproject_point(u, v, 0.0, K),
                                               cam_to_ego)
      end = ref_geometry.camera_to_ego_point(ref_geometry.unproject_point(u, v, 1.0, K),
                                             cam_to_ego)
      fall = end[2] - start[2]  # ego z per metre of z-depth
      if fall >= 0:
        continue  # at or above the horizon: flat
      ground = (lss_cfg.ground_z_m - start[2]) / fall
      if not lss_cfg.depth_min_m <= ground <= lss_cfg.depth_max_m:
        continue
      for k, depth in enumerate(bins):
        out[i, j, k] = -0.5 * ((depth - ground) / lss_cfg.depth_prior_sigma_m) ** 2
  return out
