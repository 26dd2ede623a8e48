"""Reader for Oxford (Radar) RobotCar ``mono_rear`` sessions with their INS poses.

Layout under ``--oxford-root`` (a session as downloaded, plus the SDK's ``models/`` and
``extrinsics/`` folders copied or linked next to it; docs/datasets.md, "Oxford RobotCar")::

  <root>/<session>/mono_rear/<timestamp>.png     raw Bayer (RGGB) 8-bit images, 1024 x 1024
  <root>/<session>/mono_rear.timestamps          "<timestamp> <chunk>" per image, in order
  <root>/<session>/gps/ins.csv                   header + timestamp,...,northing,easting,down,
                                                 ...,roll,pitch,yaw (INS in world, NED)
  <root>/models/mono_rear.txt                    "fx fy cx cy", then G_camera_image (4 x 4)
  <root>/models/mono_rear_distortion_lut.bin     2 x W*H float64 (x row, then y row) LUT
  <root>/extrinsics/mono_rear.txt                x y z roll pitch yaw: camera in the vehicle frame
  <root>/extrinsics/ins.txt                      x y z roll pitch yaw: INS in the vehicle frame

A frame is the SDK's ``load_image``: demosaiced as RGGB (the SDK's ``BAYER_MONO``; OpenCV
``COLOR_BayerRGGB2RGB``, bilinear like the SDK's ``demosaicing_CFA_Bayer_bilinear``) and
undistorted with the LUT (bilinear, like its ``map_coordinates(order=1)``); K is (fx, fy, cx, cy).
Its pose is the INS pose interpolated to the image timestamp (linear + slerp, the SDK's
``interpolate_poses``), chained ``world<-ins @ inv(vehicle<-ins) @ vehicle<-camera @
G_camera_image`` down to the optical camera (`data_prep.converted` holds the frame algebra).
Timestamps are microseconds. Every malformed input raises `OxfordFormatError` naming the file.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from data_prep import converted

CAMERA = "mono_rear"
# Sessions (docs/datasets.md): the paper's train / test split and the extra v2 test sessions.
TRAIN_SESSIONS = ("2019-01-11-13-24-51", "2019-01-14-14-15-12", "2019-01-15-14-24-38")
TEST_SESSIONS = ("2019-01-15-13-06-37",)
EXTRA_TEST_SESSIONS = ("2019-01-11-12-26-55", "2019-01-16-14-15-33", "2019-01-17-12-48-25")
INS_COLUMNS = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")


class OxfordFormatError(converted.ConvertError):
  """A RobotCar file is missing or malformed; the message names the file (and line)."""


def _read_lines(path: str, what: str) -> list[str]:
  return converted.read_ascii_lines(path, what, OxfordFormatError)


def _floats(path: str, line: int, fields: list[str], what: str) -> list[float]:
  try:
    values = [float(f) for f in fields]
  except ValueError:
    raise OxfordFormatError(f"{path}:{line}: {what}: expected numbers, got "
                            f"{' '.join(fields)[:80]!r}") from None
  if not np.all(np.isfinite(values)):
    raise OxfordFormatError(f"{path}:{line}: {what}: NaN or inf")
  return values


def read_xyzrpy(path: str, what: str) -> np.ndarray:
  """The SE(3) of a one-line ``x y z roll pitch yaw`` SDK extrinsics file (sensor -> vehicle)."""
  lines = [l for l in _read_lines(path, what) if l.strip()]
  if not lines:
    raise OxfordFormatError(f"{path}: empty {what} (expected 'x y z roll pitch yaw')")
  v = lines[0].split()
  if len(v) != 6:
    raise OxfordFormatError(f"{path}:1: {what}: expected 6 numbers, got {len(v)}")
  return converted.pose_from_xyzrpy(_floats(path, 1, v, what))


def read_camera_model(path: str) -> tuple[np.ndarray, np.ndarray]:
  """(K f64[3, 3], G_camera_image f64[4, 4]) of an SDK ``models/<camera>.txt``."""
  lines = [l for l in _read_lines(path, "camera model") if l.strip()]
  if len(lines) != 5:
    raise OxfordFormatError(f"{path}: {len(lines)} lines, expected 5 ('fx fy cx cy', then the 4 "
                            "rows of G_camera_image)")
  v = lines[0].split()
  if len(v) != 4:
    raise OxfordFormatError(f"{path}:1: expected 'fx fy cx cy', got {lines[0][:80]!r}")
  fx, fy, cx, cy = _floats(path, 1, v, "intrinsics")
  G = []
  for k, line in enumerate(lines[1:], start=2):
    row = line.split()
    if len(row) != 4:
      raise OxfordFormatError(f"{path}:{k}: G_camera_image row: expected 4 numbers, got {len(row)}")
    G.append(_floats(path, k, row, "G_camera_image row"))
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), np.array(G)


def read_lut(path: str, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
  """(map_x, map_y) f32[H, W] for ``cv2.remap`` from ``<camera>_distortion_lut.bin``."""
  if not os.path.isfile(path):
    raise OxfordFormatError(f"{path}: missing distortion LUT")
  lut = np.fromfile(path, np.float64)
  w, h = image_size
  if lut.size != 2 * w * h:
    raise OxfordFormatError(f"{path}: {lut.size} doubles, expected 2 x {w} x {h} = {2 * w * h} "
                            f"for the {w}x{h} images")
  lut = lut.reshape(2, h, w)
  return lut[0].astype(np.float32), lut[1].astype(np.float32)


def read_timestamps(path: str) -> tuple[np.ndarray, list[int]]:
  """(int timestamps, line numbers) of ``<camera>.timestamps`` ("<timestamp> <chunk>" lines)."""
  stamps, lines = [], []
  for number, line in enumerate(_read_lines(path, "timestamps file"), start=1):
    fields = line.split()
    if not fields:
      continue
    if len(fields) not in (1, 2) or not fields[0].isdigit():
      raise OxfordFormatError(f"{path}:{number}: expected '<timestamp> <chunk>', got "
                              f"{line[:80]!r}")
    stamps.append(int(fields[0]))
    lines.append(number)
  if not stamps:
    raise OxfordFormatError(f"{path}: no timestamps")
  converted.check_increasing(path, np.array(stamps, np.float64) * 1e-6, lines, "timestamp (s)",
                             OxfordFormatError)
  return np.array(stamps, np.int64), lines


def read_ins(path: str) -> tuple[np.ndarray, np.ndarray]:
  """(times f64[M] s, INS -> world poses f64[M, 4, 4]) of ``gps/ins.csv`` (columns by header)."""
  lines = _read_lines(path, "INS file (gps/ins.csv)")
  if not lines:
    raise OxfordFormatError(f"{path}: empty INS file")
  header = [h.strip() for h in lines[0].split(",")]
  missing = [c for c in INS_COLUMNS if c not in header]
  if missing:
    raise OxfordFormatError(f"{path}:1: header lacks column(s) {missing} (have {header})")
  cols = [header.index(c) for c in INS_COLUMNS]
  times, rows, numbers = [], [], []
  for number, line in enumerate(lines[1:], start=2):
    if not line.strip():
      continue
    fields = line.split(",")
    if len(fields) != len(header):
      raise OxfordFormatError(f"{path}:{number}: {len(fields)} fields, the header has "
                              f"{len(header)}")
    v = _floats(path, number, [fields[c] for c in cols], "INS pose")
    times.append(v[0] * 1e-6)
    rows.append(v[1:])
    numbers.append(number)
  if len(times) < 2:
    raise OxfordFormatError(f"{path}: fewer than 2 INS rows")
  t = np.array(times)
  converted.check_increasing(path, t, numbers, "timestamp (s)", OxfordFormatError)
  return t, converted.pose_from_xyzrpy(np.array(rows))


def demosaic(raw: np.ndarray) -> np.ndarray:
  """u8[H, W, 3] RGB from a u8[H, W] RGGB Bayer mosaic (bilinear)."""
  return cv2.cvtColor(raw, cv2.COLOR_BayerRGGB2RGB)


def list_sessions(root: str) -> list[str]:
  return sorted(n for n in os.listdir(root) if os.path.isdir(os.path.join(root, n, CAMERA)))


def load_session(root: str, session: str) -> converted.Session:
  """Reads and checks one session (timestamps, images, INS, camera model, extrinsics)."""
  session = session.replace("_", "-")
  base = os.path.join(root, session)
  image_dir = os.path.join(base, CAMERA)
  if not os.path.isdir(image_dir):
    have = list_sessions(root) if os.path.isdir(root) else []
    raise OxfordFormatError(f"{image_dir}: missing image folder of session {session} (have "
                            f"{have or 'none'}; expected <root>/<session>/mono_rear/*.png)")
  ts_path = os.path.join(base, f"{CAMERA}.timestamps")
  stamps, ts_lines = read_timestamps(ts_path)
  files = tuple(os.path.join(image_dir, f"{s}.png") for s in stamps)
  for f, line in zip(files, ts_lines):
    if not os.path.isfile(f):
      raise OxfordFormatError(f"{f}: missing image listed at {ts_path}:{line}")
  times = stamps.astype(np.float64) * 1e-6

  ins_path = os.path.join(base, "gps", "ins.csv")
  ins_t, ins_poses = read_ins(ins_path)
  world_T_ins = converted.poses_at(times, files, ins_t, ins_poses, ins_path,
                                   OxfordFormatError)

  model_path = os.path.join(root, "models", f"{CAMERA}.txt")
  K, G_camera_image = read_camera_model(model_path)
  head = cv2.imread(files[0], cv2.IMREAD_UNCHANGED)
  if head is None or head.ndim != 2:
    raise OxfordFormatError(f"{files[0]}: expected a single-channel (Bayer) PNG")
  size = (head.shape[1], head.shape[0])
  lut_path = os.path.join(root, "models", f"{CAMERA}_distortion_lut.bin")
  maps = read_lut(lut_path, size)
  cam_ext = os.path.join(root, "extrinsics", f"{CAMERA}.txt")
  ins_ext = os.path.join(root, "extrinsics", "ins.txt")
  vehicle_T_cam = read_xyzrpy(cam_ext, "camera extrinsics")
  vehicle_T_ins = read_xyzrpy(ins_ext, "INS extrinsics")
  cam_poses = world_T_ins @ (np.linalg.inv(vehicle_T_ins) @ vehicle_T_cam @ G_camera_image)

  def load(i: int) -> np.ndarray:
    raw = cv2.imread(files[i], cv2.IMREAD_UNCHANGED)
    if raw is None:
      raise OxfordFormatError(f"{files[i]}: cannot read or decode the PNG")
    if raw.ndim != 2 or raw.dtype != np.uint8:
      raise OxfordFormatError(f"{files[i]}: {raw.dtype}{list(raw.shape)}, expected an 8-bit "
                              "single-channel Bayer image")
    if (raw.shape[1], raw.shape[0]) != size:
      raise OxfordFormatError(f"{files[i]}: image is {raw.shape[1]}x{raw.shape[0]}, expected "
                              f"{size[0]}x{size[1]} like {files[0]}")
    return cv2.remap(demosaic(raw), maps[0], maps[1], cv2.INTER_LINEAR)

  return converted.Session(
      name=converted.staged_name(session), source=session, image_files=files, times=times, K=K,
      image_size=size, cam_poses=cam_poses, load=load,
      inputs=(ts_path, ins_path, model_path, lut_path, cam_ext, ins_ext),
      params={"dataset": "oxford", "camera": CAMERA, "bayer": "rggb"})


def convert(root: str, staged_root: str, sessions, *, overwrite: bool = False,
            progress: bool = True) -> dict[str, str]:
  """Stages `sessions` (RobotCar session names, '-' or '_') of `root` as KITTI-layout sequences."""
  if not os.path.isdir(root):
    raise OxfordFormatError(f"{root}: not a folder (expected a RobotCar root holding "
                            "<session>/mono_rear, models/, extrinsics/)")
  loaded = [load_session(root, s) for s in dict.fromkeys(sessions)]
  return converted.stage(staged_root, loaded, overwrite=overwrite, progress=progress)
