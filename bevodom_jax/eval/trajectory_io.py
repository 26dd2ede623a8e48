"""Trajectory files (KITTI poses, TUM) and ego <-> camera-0 pose conversions (NumPy, host).

KITTI: one pose per line, 12 numbers = the row-major 3x4 [R | t] of the camera-0 pose in the
world (first line identity for a GT sequence). TUM: `timestamp tx ty tz qx qy qz qw`. Writes are
atomic (`io_utils.write_atomic`: temporary file in the target folder, fsync, then `os.replace`).
The pose conversions are `bevodom_jax.poses`.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from bevodom_jax import io_utils
from bevodom_jax import poses as poses_lib

# A rotation block further than this from orthonormal is refused when writing a quaternion.
_ORTHONORMAL_TOL = 1e-4


def _data_lines(path: str | os.PathLike):
  """(line number, stripped text) of non-empty, non-comment lines."""
  with open(path) as f:
    for number, line in enumerate(f, start=1):
      text = line.strip()
      if text and not text.startswith("#"):
        yield number, text


def _parse_floats(path, number: int, text: str, count: int, layout: str) -> np.ndarray:
  fields = text.split()
  if len(fields) != count:
    raise ValueError(f"{os.fspath(path)}:{number}: expected {count} numbers ({layout}), got "
                     f"{len(fields)}")
  try:
    values = np.array([float(v) for v in fields], dtype=np.float64)
  except ValueError as e:
    raise ValueError(f"{os.fspath(path)}:{number}: not a number ({e}); expected {layout}") from None
  if not np.all(np.isfinite(values)):
    raise ValueError(f"{os.fspath(path)}:{number}: NaN or inf; expected {layout}")
  return values


# ---------------------------------------------------------------------------------------------
# KITTI.


def write_kitti(path: str | os.PathLike, poses: Any) -> None:
  """Write f64[N, 4, 4] poses as KITTI lines (row-major 3x4, `%.9e`)."""
  poses = poses_lib.as_trajectory(poses, os.fspath(path))
  lines = [" ".join(f"{v:.9e}" for v in p[:3, :4].reshape(-1)) for p in poses]
  io_utils.write_atomic(path, "".join(line + "\n" for line in lines), fsync=True)


def read_kitti(path: str | os.PathLike) -> np.ndarray:
  """Read a KITTI poses file -> f64[N, 4, 4] (last row 0 0 0 1)."""
  poses = []
  for number, text in _data_lines(path):
    values = _parse_floats(path, number, text, 12, "row-major 3x4 [R | t]")
    pose = np.eye(4)
    pose[:3, :4] = values.reshape(3, 4)
    poses.append(pose)
  if not poses:
    raise ValueError(f"{os.fspath(path)}: no poses")
  return np.stack(poses)


# ---------------------------------------------------------------------------------------------
# TUM.


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
  """f64[3, 3] rotation -> unit quaternion f64[4] in (x, y, z, w) order with w >= 0."""
  m = rot
  trace = m[0, 0] + m[1, 1] + m[2, 2]
  # Shepperd: branch on the largest of (w, x, y, z) for a stable square root.
  if trace > max(m[0, 0], m[1, 1], m[2, 2]):
    w = 0.5 * np.sqrt(1.0 + trace)
    x, y, z = (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (
        4 * w)
  elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
    x = 0.5 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
    w, y, z = (m[2, 1] - m[1, 2]) / (4 * x), (m[0, 1] + m[1, 0]) / (4 * x), (m[0, 2] + m[2, 0]) / (
        4 * x)
  elif m[1, 1] >= m[2, 2]:
    y = 0.5 * np.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
    w, x, z = (m[0, 2] - m[2, 0]) / (4 * y), (m[0, 1] + m[1, 0]) / (4 * y), (m[1, 2] + m[2, 1]) / (
        4 * y)
  else:
    z = 0.5 * np.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
    w, x, y = (m[1, 0] - m[0, 1]) / (4 * z), (m[0, 2] + m[2, 0]) / (4 * z), (m[1, 2] + m[2, 1]) / (
        4 * z)
  q = np.array([x, y, z, w])
  q /= np.linalg.norm(q)
  return -q if q[3] < 0 else q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
  """Quaternion f64[4] (x, y, z, w), normalised here -> f64[3, 3] rotation."""
  x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def write_tum(path: str | os.PathLike, times: Any, poses: Any) -> None:
  """Write TUM lines `timestamp tx ty tz qx qy qz qw` for f64[N] times and f64[N, 4, 4] poses."""
  poses = poses_lib.as_trajectory(poses, os.fspath(path))
  times = np.asarray(times, dtype=np.float64).reshape(-1)
  if times.shape[0] != poses.shape[0]:
    raise ValueError(f"{os.fspath(path)}: {times.shape[0]} timestamps for {poses.shape[0]} poses")
  lines = []
  for i, (stamp, pose) in enumerate(zip(times, poses)):
    rot = pose[:3, :3]
    off = np.max(np.abs(rot.T @ rot - np.eye(3)))
    if off > _ORTHONORMAL_TOL or np.linalg.det(rot) <= 0:
      raise ValueError(f"{os.fspath(path)}: pose {i} is not a rotation (|R^T R - I| = {off:.2e}, "
                       f"det {np.linalg.det(rot):.3f})")
    q = rotation_to_quaternion(rot)
    t = pose[:3, 3]
    lines.append(f"{stamp:.9f} " + " ".join(f"{v:.9e}" for v in (*t, *q)))
  io_utils.write_atomic(path, "".join(line + "\n" for line in lines), fsync=True)


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
  """Read a TUM file -> (times f64[N], poses f64[N, 4, 4]); '#' lines are comments."""
  times, poses = [], []
  for number, text in _data_lines(path):
    values = _parse_floats(path, number, text, 8, "timestamp tx ty tz qx qy qz qw")
    if np.linalg.norm(values[4:]) < 1e-6:
      raise ValueError(f"{os.fspath(path)}:{number}: zero quaternion")
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_rotation(values[4:])
    pose[:3, 3] = values[1:4]
    times.append(values[0])
    poses.append(pose)
  if not poses:
    raise ValueError(f"{os.fspath(path)}: no poses")
  return np.array(times), np.stack(poses)


# ---------------------------------------------------------------------------------------------
# Ego <-> camera-0 convention.


def cam0_to_ego_trajectory(poses_cam0: Any, cam_to_ego: Any, cam2_offset: Any) -> np.ndarray:
  """Ego poses `E_i = C @ (P0_i @ [I | -t2]) @ inv(C)` (DESIGN.md), f64[N, 4, 4]."""
  return poses_lib.cam0_to_ego(poses_lib.as_trajectory(poses_cam0, "poses_cam0"), cam2_offset, cam_to_ego)


def ego_to_cam0_trajectory(ego_poses: Any, cam_to_ego: Any, cam2_offset: Any) -> np.ndarray:
  """Camera-0 poses of the KITTI poses file from ego poses, relative to the first frame.

  Inverts `E_i = C @ (P0_i @ [I | -t2]) @ inv(C)`: `P0_i = inv(C) @ E_i @ C @ [I | t2]`, then
  returns `inv(P0_0) @ P0_i` so that the first line is the identity (the world of the ego poses
  does not matter). Given the GT ego poses of a sequence whose first evaluated frame is its
  frame 0, this gives back the poses file exactly (up to float rounding).

  Args:
    ego_poses: f64[N, 4, 4]; cam_to_ego: f64[4, 4]; cam2_offset: f64[3] = t2.
  Returns:
    f64[N, 4, 4].
  """
  poses_cam0 = poses_lib.ego_to_cam0(poses_lib.as_trajectory(ego_poses, "ego_poses"), cam2_offset, cam_to_ego)
  return poses_lib.relative_to_first(poses_cam0)
