"""The camera rig: KITTI-like image_2 intrinsics, P0-P3 and Tr, mounting height, frame rate.

image_2 is 1241 x 376 (fx = fy = 718.856, cx = 607.1928, cy = 185.2157), 1.65 m above the
ground, P2 with the real camera-2 baseline term. The ego origin is the camera-2 centre
(DESIGN.md); camera 0 sits at ``-t2`` in camera-2 coordinates, as in KITTI.
"""

from __future__ import annotations

import numpy as np

IMAGE_SIZE = (1241, 376)  # (W, H) of KITTI image_2 (sequences 00-02)
FX = FY = 718.856
CX, CY = 607.1928, 185.2157
# Camera-2 column of P2 as in real KITTI (fx * baseline and the small y, z offsets).
P2_COLUMN = (44.857, 0.2163, 0.002745)
P3_COLUMN = (-339.5242, 2.199936, 0.002729905)
P1_COLUMN = (-386.1448, 0.0, 0.0)
# Velodyne -> camera 0 of KITTI sequence 00 (written so that calib.txt has every KITTI field).
TR_VELO_TO_CAM = (4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
                  -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
                  9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01)
CAMERA_HEIGHT_M = 1.65
FRAME_RATE_HZ = 10.0


def camera_matrices(image_size: tuple[int, int] = IMAGE_SIZE) -> dict[str, np.ndarray]:
  """P0..P3 (f64[3, 4]) for `image_size`; a non-native size rescales K by the pixel-centre rule."""
  s_x, s_y = image_size[0] / IMAGE_SIZE[0], image_size[1] / IMAGE_SIZE[1]
  K = np.array([[FX * s_x, 0.0, (CX + 0.5) * s_x - 0.5],
                [0.0, FY * s_y, (CY + 0.5) * s_y - 0.5],
                [0.0, 0.0, 1.0]])
  K_native = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
  out = {}
  for key, column in (("P0", (0.0, 0.0, 0.0)), ("P1", P1_COLUMN), ("P2", P2_COLUMN), ("P3", P3_COLUMN)):
    t = np.linalg.solve(K_native, np.array(column))  # the camera offset in metres
    out[key] = np.concatenate([K, (K @ t)[:, None]], axis=1)
  return out
