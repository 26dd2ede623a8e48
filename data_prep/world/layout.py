"""The KITTI odometry files of a synthetic sequence: calib.txt, times.txt, camera-0 poses, PNGs.

``sequences/NN/{image_2/NNNNNN.png, calib.txt, times.txt}`` and ``poses/NN.txt`` (camera-0
poses, KITTI convention: the first camera-0 frame is the world frame), readable by
`data_prep.kitti_layout.load_sequence`.
"""

from __future__ import annotations

import cv2
import numpy as np

from bevodom_jax import poses as poses_lib
from data_prep import kitti_layout
from data_prep.world.camera import FRAME_RATE_HZ, IMAGE_SIZE, TR_VELO_TO_CAM, camera_matrices
from data_prep.world.drive import Trajectory

# Fast lossless PNG: zlib level 1, Huffman-only with the SUB filter (~12 ms, ~0.7 MB per frame,
# about KITTI's size; plain level 1 takes ~28 ms). The filter flag needs OpenCV >= 4.11.
_PNG_FLAGS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
              cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
  _PNG_FLAGS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def calib_text(image_size: tuple[int, int] = IMAGE_SIZE) -> str:
  mats = camera_matrices(image_size)
  lines = [f"{k}: {kitti_layout.format_matrix_line(mats[k])}" for k in ("P0", "P1", "P2", "P3")]
  lines.append("Tr: " + kitti_layout.format_matrix_line(np.array(TR_VELO_TO_CAM)))
  return "\n".join(lines) + "\n"


def cam_poses(traj: Trajectory, image_size: tuple[int, int] = IMAGE_SIZE
              ) -> tuple[np.ndarray, np.ndarray]:
  """(camera-2 -> city f64[N, 4, 4] for rendering, KITTI camera-0 poses f64[N, 4, 4]).

  cam2 -> city = ego_to_world @ C (C = `poses.CAM_TO_EGO`; the ego origin is the camera-2
  centre). Camera 0 from camera 2 is `poses.ego_to_cam0` with camera 2 as the ego (identity
  rig): cam0 -> city = (cam2 -> city) @ [I | t2]; KITTI poses are relative to the first one.
  (Through the real rig, inv(C) @ E @ C @ [I | t2], the files would differ in the last digit.)
  """
  _, t2 = kitti_layout.intrinsics_from_p2(camera_matrices(image_size)["P2"], "synthetic camera")
  cam2_to_world = traj.ego_to_world @ poses_lib.CAM_TO_EGO
  cam0_to_world = poses_lib.ego_to_cam0(cam2_to_world, t2, cam_to_ego=np.eye(4))
  return cam2_to_world, poses_lib.relative_to_first(cam0_to_world)


def poses_text(poses: np.ndarray) -> str:
  return "".join(kitti_layout.format_matrix_line(p[:3]) + "\n" for p in poses)


def times_text(frames: int) -> str:
  return "".join(f"{i / FRAME_RATE_HZ:.6e}\n" for i in range(frames))


def encode_png(image: np.ndarray, what: str = "an image") -> bytes:
  """The PNG file of u8[H, W, 3] RGB `image` (lossless, fast); `what` names it in errors."""
  ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), _PNG_FLAGS)
  if not ok:
    raise RuntimeError(f"PNG encoding failed for {what}")
  return png.tobytes()
