"""Reader for the KITTI odometry layout (real KITTI or the synthetic world that writes it).

Layout (``<root>`` = the KITTI root)::

  <root>/sequences/NN/image_2/000000.png ...   left colour camera, one PNG per frame
  <root>/sequences/NN/calib.txt                 P0..P3 (3x4, row-major) and Tr
  <root>/sequences/NN/times.txt                 one timestamp (s) per frame
  <root>/poses/NN.txt                           camera-0 poses, 12 numbers per line (seqs 00-10)

Frames (DESIGN.md): camera x right, y down, z forward; ego x forward, y left, z up with the origin
at the camera-2 centre. ``P2 = K [I | t2]`` with ``t2 = inv(K) P2[:, 3]``, so ``X_cam2 = X_cam0 +
t2`` and the camera-2 pose is ``pose_cam0 @ [I | -t2]``. Ego pose ``E = C pose_cam2 inv(C)`` with
``C = cam_to_ego``. Relative targets are ``T_{t+1<-t} = inv(E_{t+1}) @ E_t``.

Pure NumPy + OpenCV: no JAX, no TensorFlow. The pose algebra is `bevodom_jax.poses` (on NumPy
float64 data it never imports JAX). Every malformed input raises `KittiFormatError` naming the
file (and line / field) and what was expected.
"""

from __future__ import annotations

import dataclasses
import os
import re

import cv2
import numpy as np

from bevodom_jax import io_utils
from bevodom_jax import poses as poses_lib

# Maps camera points into ego (x fwd, y left, z up): x_ego = z_cam, y_ego = -x_cam, z_ego = -y_cam.
# f64[4, 4], read-only (`Sequence.cam_to_ego` holds a copy).
CAM_TO_EGO = poses_lib.CAM_TO_EGO

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_FRAME_NAME = re.compile(r"^(\d{6})\.png$")
# Calibration keys holding a 3x4 matrix (odometry calib.txt: P0..P3, Tr; raw: Tr_velo_to_cam ...).
_MATRIX_KEY = re.compile(r"^(P\d|Tr.*)$")
# Rotation blocks of KITTI poses are orthonormal to ~1e-6; anything worse is a corrupted file.
_ORTHONORMAL_ATOL = 1e-3


class KittiFormatError(ValueError):
  """A KITTI-layout file is missing or malformed; the message names the file and the field."""


@dataclasses.dataclass(frozen=True, eq=False)
class Sequence:
  """One KITTI odometry sequence: image paths, calibration, timestamps, camera-0 poses."""

  name: str
  root: str  # the KITTI root (holds sequences/ and poses/)
  image_paths: tuple[str, ...]  # sequences/NN/image_2/NNNNNN.png, sorted, frame i = line i
  image_size: tuple[int, int]  # (W, H) of the first image
  P2: np.ndarray  # f64[3, 4]
  K: np.ndarray  # f64[3, 3], image_2 at native resolution
  cam2_offset: np.ndarray  # f64[3], t2 = inv(K) P2[:, 3]; X_cam2 = X_cam0 + t2
  times: np.ndarray  # f64[N] seconds
  cam0_poses: np.ndarray | None  # f64[N, 4, 4] camera 0 -> world; None without poses/NN.txt
  cam_to_ego: np.ndarray  # f64[4, 4]

  @property
  def num_frames(self) -> int:
    return len(self.image_paths)

  def cam2_poses(self) -> np.ndarray:
    """f64[N, 4, 4] camera-2 -> world poses, ``pose_cam0 @ [I | -t2]``."""
    poses = self._require_poses()
    shift = np.eye(4)
    shift[:3, 3] = -self.cam2_offset
    return poses @ shift

  def ego_poses(self) -> np.ndarray:
    """f64[N, 4, 4] 6-DoF ego poses ``E_i = C pose_cam2_i inv(C)`` (C = cam_to_ego)."""
    return poses_lib.cam0_to_ego(self._require_poses(), self.cam2_offset, self.cam_to_ego)

  def ego_poses_3dof(self) -> np.ndarray:
    """f64[N, 3] (x, y, yaw) of the ego poses projected to the plane (ZYX yaw; roll, pitch, z dropped)."""
    return planar_from_pose(self.ego_poses())

  def _require_poses(self) -> np.ndarray:
    if self.cam0_poses is None:
      raise KittiFormatError(
          f"{os.path.join(self.root, 'poses', self.name + '.txt')}: sequence {self.name} has no "
          "ground-truth poses (expected for KITTI sequences 00-10 only)")
    return self.cam0_poses


# ---------------------------------------------------------------------------------------------
# Pose algebra (float64 NumPy in and out; the maths is `bevodom_jax.poses`).


def planar_from_pose(poses: np.ndarray) -> np.ndarray:
  """f64[..., 3] (x, y, yaw) from f64[..., 4, 4] poses; yaw = atan2(R10, R00) (ZYX Euler)."""
  return poses_lib.se3_to_3dof(np.asarray(poses, np.float64))


def pose_from_planar(xy_yaw: np.ndarray) -> np.ndarray:
  """f64[..., 4, 4] SE(2)-in-SE(3) poses from f64[..., 3] (x, y, yaw)."""
  return poses_lib.se3_from_xyyaw(np.asarray(xy_yaw, np.float64))


def wrap_angle(a: np.ndarray) -> np.ndarray:
  """Angles wrapped to [-pi, pi) (`poses.wrap_yaw`; float32 stays float32, the rest is float64)."""
  a = np.asarray(a)
  return poses_lib.wrap_yaw(a if a.dtype == np.float32 else a.astype(np.float64))


def relative_6dof(E_t: np.ndarray, E_t1: np.ndarray) -> np.ndarray:
  """f64[..., 4, 4] ``T_{t+1<-t} = inv(E_{t+1}) @ E_t`` (maps points of frame t into frame t+1).

  General matrix inverse (`poses.relative_pose(..., rigid=False)`): file poses are only
  orthonormal to ~1e-6.
  """
  return poses_lib.relative_pose(np.asarray(E_t, np.float64), np.asarray(E_t1, np.float64),
                                 rigid=False)


def relative_3dof(p_t: np.ndarray, p_t1: np.ndarray) -> np.ndarray:
  """f64[..., 3] (x, y, yaw) of ``T_{t+1<-t}`` between planar poses f64[..., 3] (x, y, yaw).

  `poses.relative_3dof` with the yaw wrapped to [-pi, pi).
  """
  return poses_lib.relative_3dof(np.asarray(p_t, np.float64), np.asarray(p_t1, np.float64),
                                 wrap=poses_lib.wrap_yaw)


# ---------------------------------------------------------------------------------------------
# Text files.


def _read_text(path: str, what: str) -> list[str]:
  if not os.path.isfile(path):
    raise KittiFormatError(f"{path}: missing {what}")
  try:
    with open(path, "r", encoding="ascii") as f:
      return f.read().splitlines()
  except (OSError, UnicodeDecodeError) as e:
    raise KittiFormatError(f"{path}: cannot read {what} as ASCII text ({e})") from None


def _content_lines(path: str, lines: list[str]) -> list[tuple[int, str]]:
  """(1-based line number, stripped text); trailing blank lines dropped, inner blank lines rejected."""
  while lines and not lines[-1].strip():
    lines = lines[:-1]
  out = []
  for number, line in enumerate(lines, start=1):
    text = line.strip()
    if not text:
      raise KittiFormatError(f"{path}:{number}: blank line inside the file (expected one record per "
                             "line, frames in order)")
    out.append((number, text))
  return out


def _parse_numbers(path: str, number: int, text: str, count: int | None, what: str) -> np.ndarray:
  fields = text.split()
  if count is not None and len(fields) != count:
    raise KittiFormatError(f"{path}:{number}: {what}: expected {count} numbers, got {len(fields)}")
  try:
    values = np.array([float(v) for v in fields], np.float64)
  except ValueError:
    raise KittiFormatError(f"{path}:{number}: {what}: expected numbers, got {text[:80]!r}") from None
  if not np.all(np.isfinite(values)):
    raise KittiFormatError(f"{path}:{number}: {what}: NaN or inf in {text[:80]!r}")
  return values


def read_calib(path: str, required: tuple[str, ...] = ("P2",)) -> dict[str, np.ndarray]:
  """``KEY: numbers`` lines -> dict; P0..P3 and Tr* must hold 12 numbers and become f64[3, 4]."""
  calib: dict[str, np.ndarray] = {}
  for number, text in _content_lines(path, _read_text(path, "calibration file (calib.txt)")):
    key, sep, rest = text.partition(":")
    key = key.strip()
    if not sep or not key:
      raise KittiFormatError(f"{path}:{number}: expected 'KEY: numbers', got {text[:80]!r}")
    if key in calib:
      raise KittiFormatError(f"{path}:{number}: field {key} appears twice")
    if _MATRIX_KEY.match(key):
      calib[key] = _parse_numbers(path, number, rest, 12, f"field {key}").reshape(3, 4)
    else:
      calib[key] = _parse_numbers(path, number, rest, None, f"field {key}")
  for key in required:
    if key not in calib:
      raise KittiFormatError(f"{path}: missing field '{key}:' (expected a line '{key}: <12 numbers>')")
  return calib


def read_poses(path: str) -> np.ndarray:
  """f64[N, 4, 4] poses from a KITTI pose file (12 numbers per line, row-major 3x4)."""
  rows = []
  for number, text in _content_lines(path, _read_text(path, "pose file")):
    values = _parse_numbers(path, number, text, 12, f"pose {len(rows)}")
    pose = np.eye(4)
    pose[:3] = values.reshape(3, 4)
    rot = pose[:3, :3]
    err = np.abs(rot.T @ rot - np.eye(3)).max()
    if err > _ORTHONORMAL_ATOL or np.linalg.det(rot) < 0:
      raise KittiFormatError(f"{path}:{number}: pose {len(rows)}: rotation block is not a rotation "
                             f"(|R^T R - I| = {err:.2e}, det = {np.linalg.det(rot):.3f})")
    rows.append(pose)
  if not rows:
    raise KittiFormatError(f"{path}: pose file is empty (expected one line of 12 numbers per frame)")
  return np.stack(rows)


def read_times(path: str) -> np.ndarray:
  """f64[N] timestamps in seconds, one per line, strictly increasing."""
  values = []
  for number, text in _content_lines(path, _read_text(path, "timestamp file (times.txt)")):
    values.append(_parse_numbers(path, number, text, 1, f"time {len(values)}")[0])
    if len(values) > 1 and values[-1] <= values[-2]:
      raise KittiFormatError(f"{path}:{number}: time {len(values) - 1} = {values[-1]} is not after "
                             f"the previous {values[-2]} (expected strictly increasing times)")
  if not values:
    raise KittiFormatError(f"{path}: timestamp file is empty (expected one time per frame)")
  return np.array(values, np.float64)


def write_atomic(path: str, data: bytes | str) -> None:
  """Writes `data` (bytes or ASCII text) to ``<path>.tmp-<pid>``, then renames it into place."""
  io_utils.write_atomic(path, data, encoding="ascii", tmp_path=f"{path}.tmp-{os.getpid()}")


def format_matrix_line(values: np.ndarray) -> str:
  """KITTI's '%e' row-major text for a 3x4 matrix (no key)."""
  return " ".join(f"{v:.12e}" for v in np.asarray(values, np.float64).reshape(-1))


# ---------------------------------------------------------------------------------------------
# Images.


def _png_size(path: str) -> tuple[int, int]:
  """(W, H) from the PNG IHDR chunk, without decoding."""
  try:
    with open(path, "rb") as f:
      head = f.read(24)
  except OSError as e:
    raise KittiFormatError(f"{path}: cannot read image ({e})") from None
  if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
    raise KittiFormatError(f"{path}: not a PNG file (expected the PNG signature and an IHDR chunk)")
  return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def load_image_rgb(path: str) -> np.ndarray:
  """u8[H, W, 3] RGB image; `KittiFormatError` on a missing, unreadable or truncated PNG."""
  try:
    data = np.fromfile(path, np.uint8)
  except OSError as e:
    raise KittiFormatError(f"{path}: cannot read image ({e})") from None
  raw = data.tobytes()
  if raw[:8] == _PNG_SIGNATURE and not raw.endswith(_PNG_IEND):
    # libpng decodes a cut-off file into a partly grey image with only a warning: reject it here.
    raise KittiFormatError(f"{path}: truncated PNG ({len(raw)} bytes, no IEND chunk at the end)")
  image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
  if image is None:
    raise KittiFormatError(f"{path}: cannot decode image ({data.size} bytes; expected a PNG/JPEG)")
  if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
    raise KittiFormatError(f"{path}: decoded to {image.dtype}{list(image.shape)}, expected u8[H, W, 3]")
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


# ---------------------------------------------------------------------------------------------
# Sequences.


def _sequences_dir(kitti_root: str) -> str:
  seq_dir = os.path.join(kitti_root, "sequences")
  if not os.path.isdir(seq_dir):
    raise KittiFormatError(f"{seq_dir}: missing folder (expected a KITTI odometry root holding "
                           "sequences/NN/image_2, calib.txt, times.txt)")
  return seq_dir


def list_sequences(kitti_root: str) -> list[str]:
  """Sorted names of ``sequences/*`` folders holding ``image_2`` (hidden folders are skipped)."""
  seq_dir = _sequences_dir(kitti_root)
  return sorted(n for n in os.listdir(seq_dir)
                if not n.startswith(".") and os.path.isdir(os.path.join(seq_dir, n, "image_2")))


def intrinsics_from_p2(P2: np.ndarray, path: str) -> tuple[np.ndarray, np.ndarray]:
  """(K f64[3, 3], t2 f64[3]) from ``P2 = K [I | t2]``; checks K's pinhole form."""
  K = np.array(P2[:, :3], np.float64)
  if (abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1) > 1e-9
      or K[0, 0] <= 0 or K[1, 1] <= 0):
    raise KittiFormatError(f"{path}: field P2: left 3x3 block {K.tolist()} is not a pinhole K "
                           "(expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0)")
  return K, np.linalg.solve(K, P2[:, 3])


def load_sequence(kitti_root: str, name: str, *, require_poses: bool = False,
                  check_images: bool = False) -> Sequence:
  """Reads and validates one sequence (images listed, calib, times, poses when present).

  `require_poses`: a missing ``poses/NN.txt`` is an error (else `cam0_poses` is None).
  `check_images`: decode every image (slow: ~20 ms each) and check it has the first image's size.
  """
  seq_path = os.path.join(_sequences_dir(kitti_root), name)
  if not os.path.isdir(seq_path):
    raise KittiFormatError(f"{seq_path}: missing sequence folder (have {list_sequences(kitti_root)})")
  calib_path = os.path.join(seq_path, "calib.txt")
  P2 = read_calib(calib_path, required=("P2",))["P2"]
  K, t2 = intrinsics_from_p2(P2, calib_path)

  image_dir = os.path.join(seq_path, "image_2")
  if not os.path.isdir(image_dir):
    raise KittiFormatError(f"{image_dir}: missing folder (expected image_2/NNNNNN.png)")
  names = sorted(n for n in os.listdir(image_dir) if n.lower().endswith(".png"))
  if not names:
    raise KittiFormatError(f"{image_dir}: empty sequence (no .png images)")
  for index, n in enumerate(names):
    m = _FRAME_NAME.match(n)
    if m is None or int(m.group(1)) != index:
      raise KittiFormatError(f"{os.path.join(image_dir, n)}: expected frame {index:06d}.png here "
                             "(frames must be named 000000.png, 000001.png, ... without gaps)")
  paths = tuple(os.path.join(image_dir, n) for n in names)
  image_size = _png_size(paths[0])

  times_path = os.path.join(seq_path, "times.txt")
  times = read_times(times_path)
  if len(times) != len(paths):
    raise KittiFormatError(f"{times_path}: {len(times)} timestamps for {len(paths)} images in "
                           f"{image_dir} (expected one per image)")

  poses_path = os.path.join(kitti_root, "poses", f"{name}.txt")
  poses = None
  if os.path.isfile(poses_path):
    poses = read_poses(poses_path)
    if len(poses) != len(paths):
      raise KittiFormatError(f"{poses_path}: {len(poses)} poses for {len(paths)} images in "
                             f"{image_dir} (expected one per image)")
  elif require_poses:
    raise KittiFormatError(f"{poses_path}: missing pose file (required for sequence {name})")

  if check_images:
    for path in paths:
      h, w = load_image_rgb(path).shape[:2]
      if (w, h) != image_size:
        raise KittiFormatError(f"{path}: image is {w}x{h}, expected {image_size[0]}x{image_size[1]} "
                               f"like {paths[0]}")

  return Sequence(name=name, root=kitti_root, image_paths=paths, image_size=image_size, P2=P2, K=K,
                  cam2_offset=t2, times=times, cam0_poses=poses, cam_to_ego=CAM_TO_EGO.copy())
