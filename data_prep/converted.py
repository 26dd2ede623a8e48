"""NCLT / Oxford RobotCar frames converted into a KITTI-odometry-layout root (the shared part).

The readers `data_prep.nclt` and `data_prep.oxford` turn one session of their dataset into a
`Session`: the processed RGB frames (demosaiced, undistorted, rotated, cropped as that dataset
needs; docs/datasets.md), their pinhole K, their timestamps and the optical camera -> world poses.
`stage` writes sessions as ``<staged>/sequences/<name>/{image_2/NNNNNN.png, calib.txt, times.txt,
converted.json}`` + ``<staged>/poses/<name>.txt``, which `data_prep.kitti_layout` reads and
`data_prep.kitti.build_cache` turns into the same TFRecords as KITTI (`example_spec`); training,
evaluation, the classical baseline and the reports then run unchanged.

Coordinate frames, all in this one place (docs/datasets.md, "Coordinate frames"):

- NCLT and Oxford express their body / vehicle / INS / world frames NED-like: x forward, **y right,
  z down**. Their 6-number poses ``(x, y, z, roll, pitch, yaw)`` are ``[Rz(yaw) Ry(pitch) Rx(roll)
  | t]`` (`pose_from_xyzrpy`, the NCLT devkit's ``ssc_to_homo`` and the RobotCar SDK's
  ``build_se3_transform``). The readers only ever chain transforms *within* these frames, down to
  the optical camera (x right, y down, z forward); nothing is mirrored.
- The staged camera-0 poses are the optical camera poses relative to the first frame (KITTI's
  convention), with ``P2 = K [I | 0]``, so the project's ego frame (x forward, y left, z up,
  `poses.CAM_TO_EGO`, origin at the camera centre) is attached to that camera, exactly as for
  KITTI. Oxford's ``mono_rear`` looks backwards: its ego x is the vehicle's -x, so "ahead of the
  camera" is the paper's crop "behind the vehicle" (docs/datasets.md).
- `flu_to_ned` is the one conversion between the project's x-forward / y-left / z-up frames and
  the datasets' y-right / z-down ones (the synthetic writers use it to write dataset files).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
from typing import Any, Callable, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from data_prep import kitti_layout

CONVERTER_VERSION = 1
_RECORD = "converted.json"
_MARKER = ".complete"

# x forward, y left, z up  <->  x forward, y right, z down (its own inverse, det +1).
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])
_FLIP.setflags(write=False)


class ConvertError(kitti_layout.KittiFormatError):
  """A dataset file is missing or malformed; the message names the file (and line)."""


def flu_to_ned(T: np.ndarray) -> np.ndarray:
  """A pose / transform between x-fwd-y-left-z-up frames re-expressed between the matching
  x-fwd-y-right-z-down frames (``F T F``, F = diag(1, -1, -1)); also the inverse conversion."""
  return _FLIP @ np.asarray(T, np.float64) @ _FLIP


def pose_from_xyzrpy(xyzrpy: Any) -> np.ndarray:
  """f64[..., 4, 4] ``[Rz(yaw) Ry(pitch) Rx(roll) | (x, y, z)]`` from f64[..., 6] (radians)."""
  v = np.asarray(xyzrpy, np.float64)
  out = np.zeros(v.shape[:-1] + (4, 4))
  out[..., :3, :3] = Rotation.from_euler("ZYX", v[..., [5, 4, 3]].reshape(-1, 3)).as_matrix(
  ).reshape(v.shape[:-1] + (3, 3))
  out[..., :3, 3] = v[..., :3]
  out[..., 3, 3] = 1.0
  return out


def xyzrpy_from_pose(T: Any) -> np.ndarray:
  """f64[..., 6] (x, y, z, roll, pitch, yaw) of f64[..., 4, 4] poses (inverse of the above)."""
  T = np.asarray(T, np.float64)
  ypr = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_euler("ZYX")
  ypr = ypr.reshape(T.shape[:-2] + (3,))
  return np.concatenate([T[..., :3, 3], ypr[..., ::-1]], axis=-1)


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
  """Poses at `query` times: positions linear, rotations slerped between the bracketing samples
  (the RobotCar SDK's ``interpolate_poses``). `times` strictly increasing; `query` inside."""
  times, query = np.asarray(times, np.float64), np.asarray(query, np.float64)
  if len(times) == 1:
    return np.repeat(poses[:1], len(query), axis=0)
  rot = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))(query).as_matrix()
  out = np.repeat(np.eye(4)[None], len(query), axis=0)
  out[:, :3, :3] = rot
  for k in range(3):
    out[:, k, 3] = np.interp(query, times, poses[:, k, 3])
  return out


def read_ascii_lines(path: str, what: str, error: type = None) -> list[str]:
  """The lines of the ASCII text file `path`; `error` (default `ConvertError`) naming the file
  and `what` it should hold when it is missing or not ASCII text."""
  error = error or ConvertError
  if not os.path.isfile(path):
    raise error(f"{path}: missing {what}")
  try:
    with open(path, encoding="ascii") as f:
      return f.read().splitlines()
  except (OSError, UnicodeDecodeError) as e:
    raise error(f"{path}: cannot read {what} as ASCII text ({e})") from None


def check_increasing(path: str, times: np.ndarray, lines: Sequence[int], what: str,
                     error: type = None) -> None:
  """`error` (default `ConvertError`) naming ``path:line`` at the first time not after its
  predecessor."""
  bad = np.nonzero(np.diff(times) <= 0)[0]
  if len(bad):
    k = int(bad[0]) + 1
    raise (error or ConvertError)(
        f"{path}:{lines[k]}: {what} {float(times[k]):.6f} is not after the previous one "
        f"{float(times[k - 1]):.6f} (line {lines[k - 1]}; expected strictly increasing "
        "timestamps)")


def poses_at(image_times: np.ndarray, image_files: Sequence[str], gt_times: np.ndarray,
             gt_poses: np.ndarray, gt_path: str, error: type = None) -> np.ndarray:
  """Ground truth interpolated to the image times; an image outside the GT span is an `error`
  (default `ConvertError`)."""
  outside = np.nonzero((image_times < gt_times[0]) | (image_times > gt_times[-1]))[0]
  if len(outside):
    k = int(outside[0])
    raise (error or ConvertError)(
        f"{image_files[k]}: image without a pose: its time {image_times[k]:.6f} s "
        f"lies outside the ground truth of {gt_path} ({gt_times[0]:.6f} .. "
        f"{gt_times[-1]:.6f} s); {len(outside)} such image(s)")
  return interpolate_poses(gt_times, gt_poses, image_times)


@dataclasses.dataclass(frozen=True, eq=False)
class Session:
  """One session of a dataset, ready to stage: frame i = image_files[i] processed by `load`."""

  name: str  # the staged sequence name (KITTI split rules: letters, digits, '_', '.')
  source: str  # the dataset's own session name, e.g. 2012-01-08
  image_files: tuple[str, ...]
  times: np.ndarray  # f64[N] seconds (the dataset's clock)
  K: np.ndarray  # f64[3, 3] of the processed frames
  image_size: tuple[int, int]  # (W, H) of the processed frames
  cam_poses: np.ndarray  # f64[N, 4, 4] optical camera -> dataset world (NED-like)
  load: Callable[[int], np.ndarray]  # i -> u8[H, W, 3] RGB processed frame
  inputs: tuple[str, ...]  # every file the frames depend on (fingerprinted)
  params: dict  # processing parameters (fingerprinted)

  @property
  def num_frames(self) -> int:
    return len(self.image_files)


def staged_name(session: str) -> str:
  """The sequence name of a dataset session: '-' -> '_' (2012-01-08 -> 2012_01_08)."""
  return session.replace("-", "_")


def _fingerprint(session: Session) -> str:
  h = hashlib.sha256()
  h.update(json.dumps({"version": CONVERTER_VERSION, "params": session.params,
                       "size": list(session.image_size)}, sort_keys=True).encode())
  for a in (session.K, session.times, session.cam_poses):
    h.update(np.ascontiguousarray(a, np.float64).tobytes())
  for path in tuple(session.inputs) + tuple(session.image_files):
    st = os.stat(path)
    h.update(f"{path}:{st.st_size}:{st.st_mtime_ns}".encode())
  return h.hexdigest()


def calib_text(K: np.ndarray) -> str:
  P = np.concatenate([np.asarray(K, np.float64), np.zeros((3, 1))], axis=1)
  lines = [f"{k}: {kitti_layout.format_matrix_line(P)}" for k in ("P0", "P1", "P2", "P3")]
  return "\n".join(lines) + "\n"


def _png(image: np.ndarray, what: str) -> bytes:
  ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                         [cv2.IMWRITE_PNG_COMPRESSION, 1])
  if not ok:
    raise RuntimeError(f"PNG encoding failed for {what}")
  return png.tobytes()


def stage(staged_root: str, sessions: Sequence[Session], *, overwrite: bool = False,
          progress: bool = True) -> dict[str, str]:
  """Writes (or reuses) each session as a KITTI-layout sequence under `staged_root`.

  A sequence is reused when its recorded fingerprint (inputs' sizes and mtimes, poses, K,
  parameters) matches; else it is written to ``sequences/.<name>.partial`` and renamed into place
  after its poses file. Returns name -> "reused" | "converted".
  """
  seq_root = os.path.join(staged_root, "sequences")
  pose_root = os.path.join(staged_root, "poses")
  os.makedirs(seq_root, exist_ok=True)
  os.makedirs(pose_root, exist_ok=True)
  status = {}
  for s in sessions:
    final = os.path.join(seq_root, s.name)
    fp = _fingerprint(s)
    try:
      with open(os.path.join(final, _RECORD)) as f:
        old = json.load(f).get("fingerprint")
    except (OSError, ValueError, AttributeError):
      old = None
    if (old == fp and not overwrite and os.path.isfile(os.path.join(final, _MARKER))
        and os.path.isfile(os.path.join(pose_root, f"{s.name}.txt"))):
      status[s.name] = "reused"
      continue
    if progress:
      print(f"converting {s.source} ({s.num_frames} frames) -> {final}", file=sys.stderr)
    partial = os.path.join(seq_root, f".{s.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    os.makedirs(os.path.join(partial, "image_2"))
    for i in range(s.num_frames):
      image = s.load(i)
      if image.shape != (s.image_size[1], s.image_size[0], 3):
        raise ConvertError(f"{s.image_files[i]}: processed to {image.shape[1]}x{image.shape[0]}, "
                           f"expected {s.image_size[0]}x{s.image_size[1]} like the first frame")
      kitti_layout.write_atomic(os.path.join(partial, "image_2", f"{i:06d}.png"),
                                _png(image, s.image_files[i]))
    kitti_layout.write_atomic(os.path.join(partial, "calib.txt"), calib_text(s.K))
    t = np.asarray(s.times, np.float64)
    kitti_layout.write_atomic(os.path.join(partial, "times.txt"),
                              "".join(f"{v:.6f}\n" for v in t - t[0]))
    cam0 = np.linalg.inv(s.cam_poses[0]) @ s.cam_poses  # KITTI: the first frame is the world
    kitti_layout.write_atomic(os.path.join(partial, _RECORD), json.dumps({
        "fingerprint": fp, "converter_version": CONVERTER_VERSION, "source_session": s.source,
        "params": s.params, "first_time_s": float(t[0]),
        "frames": [os.path.abspath(p) for p in s.image_files]}, indent=1))
    kitti_layout.write_atomic(os.path.join(pose_root, f"{s.name}.txt"),
                              "".join(kitti_layout.format_matrix_line(p[:3]) + "\n" for p in cam0))
    kitti_layout.write_atomic(os.path.join(partial, _MARKER), "")
    if os.path.isdir(final):
      shutil.rmtree(final)
    os.replace(partial, final)
    status[s.name] = "converted"
  return status


def staged_root_for(kind: str, source_root: str, cache_dir: str) -> str:
  """``<cache_dir>/converted/<kind>-<root name>-<hash of its real path>``."""
  root = os.path.realpath(source_root)
  key = hashlib.sha256(root.encode()).hexdigest()[:10]
  return os.path.join(os.path.abspath(cache_dir), "converted",
                      f"{kind}-{os.path.basename(root) or 'root'}-{key}")
