"""Shared fixtures of the lift-splat tests (test_lss.py, test_kernel_variants.py)."""

import numpy as np

from bevodom_jax import config as config_lib
from bevodom_jax import geometry

K_KITTI = np.array([[718.856, 0.0, 607.19], [0.0, 718.856, 185.22], [0.0, 0.0, 1.0]])
KITTI_HW = (376, 1241)

# Small world: 16 x 16 grid of 0.8 m, crop 8 x 8 cells ahead; the crop reaches the grid's far edge,
# so a halo there covers cells outside the full grid (they must stay 0).
SMALL = config_lib.LSSConfig(depth_min_m=1.3, depth_max_m=9.3, depth_step_m=1.0,
                             context_channels=3, grid_min_m=(-6.4, -6.4), cell_m=0.8,
                             grid_shape=(16, 16), z_range_m=(-1.5, 1.0), crop_x0=8, crop_y0=4,
                             crop_shape=(8, 8))
SMALL_HW, SMALL_STRIDE = (32, 64), 8


def small_cameras():
  K = geometry.resize_intrinsics(K_KITTI, KITTI_HW, SMALL_HW)
  K2 = K.copy()
  K2[0, 0] *= 0.8  # wider field of view
  cam_to_ego2 = (geometry.se3_from_3dof(0.3, -0.2, 0.25) @ geometry.CAM_TO_EGO.astype(np.float64))
  cam_to_ego2[2, 3] = 0.1
  return (np.stack([K, K2]).astype(np.float32),
          np.stack([geometry.CAM_TO_EGO, cam_to_ego2]).astype(np.float32))
