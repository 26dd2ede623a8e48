"""Reader for NCLT (University of Michigan North Campus Long-Term) Ladybug3 Cam 5 sessions.

Layout under ``--nclt-root`` (as downloaded and unpacked; docs/datasets.md, "NCLT")::

  <root>/<date>/lb3/Cam5/<utime>.tiff            raw Cam 5 images (1616 x 1232, stored rotated)
  <root>/ground_truth/groundtruth_<date>.csv     utime,x,y,z,roll,pitch,yaw (body in world, NED)
      (or <root>/<date>/groundtruth_<date>.csv)
  <root>/cam_params/K_cam5.csv                   3 x 3 K of the undistorted, unrotated image
  <root>/cam_params/x_lb3_c5.csv                 x,y,z,roll,pitch,yaw (deg): Cam 5 in the lb3 frame
  <root>/cam_params/U2D_Cam5_<W>X<H>.txt         undistortion map (or <root>/U2D/U2D_Cam5_*.txt)

A frame is the devkit's undistortion (``cv2.remap`` with the U2D map), the authors' crop (rows
150-1049, columns 400-999 of the 1616 x 1232 image; only at that native size, docs/datasets.md),
then a 90 degree clockwise rotation to upright; K follows each step. Its pose is the ground truth
interpolated to the image's utime, chained to the camera through ``x_body_lb3`` (the devkit's
fixed lb3 -> body transform) and ``x_lb3_c5`` (`data_prep.converted` holds the frame algebra).
Every malformed input raises `NcltFormatError` naming the file (and line).
"""

from __future__ import annotations

import glob
import os
import re

import cv2
import numpy as np

from data_prep import converted

CAMERA = 5
# lb3 -> body (x, y, z m; roll, pitch, yaw deg), the NCLT devkit's project_vel_to_cam.py constant.
X_BODY_LB3 = (0.035, 0.002, -1.23, -179.93, -0.23, 0.50)
# The authors' crop of the undistorted 1616 x 1232 image: rows [150, 1050), cols [400, 1000).
NATIVE_SIZE = (1616, 1232)
PAPER_CROP = (400, 150, 600, 900)  # (x0, y0, w, h) in unrotated pixels
# Sessions (docs/datasets.md): the paper's train / test split, and the extra v2 test sessions.
TRAIN_SESSIONS = ("2012-01-08", "2012-02-04", "2013-04-05")
TEST_SESSIONS = ("2012-03-17",)
EXTRA_TEST_SESSIONS = ("2012-02-02", "2012-02-19", "2012-08-20")
# Cam 5 image rotation to upright (cv2.ROTATE_90_CLOCKWISE): X_up = -Y_raw, Y_up = X_raw.
UP_FROM_RAW = np.array([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                        [0.0, 0.0, 0.0, 1.0]])
UP_FROM_RAW.setflags(write=False)
_UTIME = re.compile(r"^(\d+)\.tiff?$")


class NcltFormatError(converted.ConvertError):
  """An NCLT file is missing or malformed; the message names the file (and line)."""


def pose_from_ssc(ssc, degrees: bool) -> np.ndarray:
  """The devkit's ``ssc_to_homo``: [Rz(h) Ry(p) Rx(r) | t] of (x, y, z, r, p, h)."""
  v = np.asarray(ssc, np.float64).copy()
  if degrees:
    v[..., 3:] = np.radians(v[..., 3:])
  return converted.pose_from_xyzrpy(v)


def _read_lines(path: str, what: str) -> list[str]:
  return converted.read_ascii_lines(path, what, NcltFormatError)


def _numbers(path: str, line: int, text: str, count: int, what: str,
             sep: str | None) -> list[float]:
  fields = text.split(sep) if sep else text.split()
  if len(fields) != count:
    raise NcltFormatError(f"{path}:{line}: {what}: expected {count} numbers, got {len(fields)}")
  try:
    return [float(f) for f in fields]
  except ValueError:
    raise NcltFormatError(f"{path}:{line}: {what}: expected numbers, got {text[:80]!r}") from None


def read_groundtruth(path: str) -> tuple[np.ndarray, np.ndarray]:
  """(times f64[M] s, body -> world poses f64[M, 4, 4]) of ``groundtruth_<date>.csv``.

  Rows ``utime,x,y,z,roll,pitch,yaw`` (microseconds, metres, radians); rows holding NaN (the real
  files start with some) are skipped; utimes must increase strictly.
  """
  times, rows, lines = [], [], []
  for number, line in enumerate(_read_lines(path, "ground-truth file"), start=1):
    text = line.strip()
    if not text:
      continue
    v = _numbers(path, number, text, 7, "ground-truth row (utime,x,y,z,roll,pitch,yaw)", ",")
    if not np.all(np.isfinite(v)):
      continue
    times.append(v[0] * 1e-6)
    rows.append(v[1:])
    lines.append(number)
  if len(times) < 2:
    raise NcltFormatError(f"{path}: fewer than 2 ground-truth rows (expected "
                          "utime,x,y,z,roll,pitch,yaw lines)")
  t = np.array(times)
  converted.check_increasing(path, t, lines, "utime (s)", NcltFormatError)
  return t, pose_from_ssc(np.array(rows), degrees=False)


def read_matrix_csv(path: str, shape: tuple[int, int], what: str) -> np.ndarray:
  rows = []
  for number, line in enumerate(_read_lines(path, what), start=1):
    if line.strip():
      rows.append(_numbers(path, number, line.strip(), shape[1], what, ","))
  if len(rows) != shape[0]:
    raise NcltFormatError(f"{path}: {what}: expected {shape[0]} line(s) of {shape[1]} "
                          f"comma-separated numbers, got {len(rows)}")
  return np.array(rows, np.float64)


_U2D_CACHE: dict = {}


def read_u2d(path: str) -> tuple[np.ndarray, np.ndarray]:
  """(map_u, map_v) f32[H, W] for ``cv2.remap`` from a devkit ``U2D_Cam*_WxH.txt`` map.

  First line holds the size (its digits and commas give ``W,H``, as in ``width/cols = 1616 ,
  height/rows = 1232``); then one line ``row col v u`` per undistorted pixel (devkit undistort.py).
  Parsed maps are kept per (path, size, mtime): the native map has 2 million lines.
  """
  try:
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
  except OSError:
    key = None
  if key is not None and key in _U2D_CACHE:
    return _U2D_CACHE[key]
  maps = _parse_u2d(path)
  if key is not None:
    _U2D_CACHE.clear()
    _U2D_CACHE[key] = maps
  return maps


def _parse_u2d(path: str) -> tuple[np.ndarray, np.ndarray]:
  lines = _read_lines(path, "undistortion map")
  if not lines:
    raise NcltFormatError(f"{path}: empty undistortion map")
  size = [c for c in re.sub(r"[^0-9,]", "", lines[0]).split(",") if c]
  if len(size) != 2:
    raise NcltFormatError(f"{path}:1: expected the size 'width/cols = W , height/rows = H', got "
                          f"{lines[0][:80]!r}")
  w, h = int(size[0]), int(size[1])
  body = [l for l in lines[1:] if l.strip()]
  if len(body) != w * h:
    raise NcltFormatError(f"{path}: {len(body)} map lines for a {w}x{h} image (expected {w * h}, "
                          "one 'row col v u' line per pixel)")
  try:
    data = np.loadtxt(body, dtype=np.float64, ndmin=2)
  except ValueError as e:
    raise NcltFormatError(f"{path}: malformed map line ({e}); expected 'row col v u'") from None
  if data.shape[1] != 4:
    raise NcltFormatError(f"{path}: map lines hold {data.shape[1]} numbers, expected 4 "
                          "('row col v u')")
  r, c = data[:, 0].astype(np.int64), data[:, 1].astype(np.int64)
  if r.min() < 0 or r.max() >= h or c.min() < 0 or c.max() >= w:
    raise NcltFormatError(f"{path}: map pixel outside the {w}x{h} image")
  map_u = np.zeros((h, w), np.float32)
  map_v = np.zeros((h, w), np.float32)
  map_u[r, c] = data[:, 3]
  map_v[r, c] = data[:, 2]
  return map_u, map_v


def _find(paths: list[str], what: str) -> str:
  for p in paths:
    hits = sorted(glob.glob(p))
    if hits:
      return hits[0]
  raise NcltFormatError(f"{paths[0]}: missing {what} (also looked for {', '.join(paths[1:])})")


def process_frame(raw: np.ndarray, maps: tuple[np.ndarray, np.ndarray],
                  crop: tuple[int, int, int, int] | None) -> np.ndarray:
  """Raw RGB -> undistorted (remap), cropped (x0, y0, w, h), rotated 90 degrees clockwise."""
  image = cv2.remap(raw, maps[0], maps[1], cv2.INTER_LINEAR)
  if crop is not None:
    x0, y0, w, h = crop
    image = image[y0:y0 + h, x0:x0 + w]
  return np.ascontiguousarray(cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE))


def upright_K(K: np.ndarray, raw_size: tuple[int, int],
              crop: tuple[int, int, int, int] | None) -> np.ndarray:
  """K of `process_frame`'s output from K of the undistorted raw (W, H) image."""
  K = np.asarray(K, np.float64).copy()
  h = raw_size[1]
  if crop is not None:
    K[0, 2] -= crop[0]
    K[1, 2] -= crop[1]
    h = crop[3]
  fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
  return np.array([[fy, 0.0, h - 1 - cy], [0.0, fx, cx], [0.0, 0.0, 1.0]])


def _read_raw(path: str) -> np.ndarray:
  image = cv2.imread(path, cv2.IMREAD_COLOR)
  if image is None:
    raise NcltFormatError(f"{path}: cannot read or decode the image (expected a TIFF)")
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def list_sessions(root: str) -> list[str]:
  return sorted(n for n in os.listdir(root)
                if os.path.isdir(os.path.join(root, n, "lb3", f"Cam{CAMERA}")))


def load_session(root: str, session: str) -> converted.Session:
  """Reads and checks one session (images listed, GT read and interpolated, calibration)."""
  session = session.replace("_", "-")
  image_dir = os.path.join(root, session, "lb3", f"Cam{CAMERA}")
  if not os.path.isdir(image_dir):
    have = list_sessions(root) if os.path.isdir(root) else []
    raise NcltFormatError(f"{image_dir}: missing image folder of session {session} (have "
                          f"{have or 'none'}; expected <root>/<date>/lb3/Cam5/<utime>.tiff)")
  names = sorted((n for n in os.listdir(image_dir) if _UTIME.match(n)),
                 key=lambda n: int(_UTIME.match(n).group(1)))
  if not names:
    raise NcltFormatError(f"{image_dir}: no <utime>.tiff images")
  files = tuple(os.path.join(image_dir, n) for n in names)
  times = np.array([int(_UTIME.match(n).group(1)) for n in names], np.float64) * 1e-6

  gt_path = _find([os.path.join(root, "ground_truth", f"groundtruth_{session}.csv"),
                   os.path.join(root, session, f"groundtruth_{session}.csv")],
                  f"ground-truth file of session {session}")
  gt_t, gt_body = read_groundtruth(gt_path)
  body = converted.poses_at(times, files, gt_t, gt_body, gt_path, NcltFormatError)

  params_dir = os.path.join(root, "cam_params")
  k_path = os.path.join(params_dir, f"K_cam{CAMERA}.csv")
  x_path = os.path.join(params_dir, f"x_lb3_c{CAMERA}.csv")
  K_raw = read_matrix_csv(k_path, (3, 3), "intrinsics (3 lines of 3 numbers)")
  x_lb3_c = read_matrix_csv(x_path, (1, 6), "extrinsics (x,y,z,roll,pitch,yaw in degrees)")[0]
  u2d_path = _find([os.path.join(params_dir, f"U2D_Cam{CAMERA}_*.txt"),
                    os.path.join(root, "U2D", f"U2D_Cam{CAMERA}_*.txt")],
                   f"undistortion map U2D_Cam{CAMERA}_<W>X<H>.txt")
  maps = read_u2d(u2d_path)
  raw_size = (maps[0].shape[1], maps[0].shape[0])
  crop = PAPER_CROP if raw_size == NATIVE_SIZE else None
  K = upright_K(K_raw, raw_size, crop)
  out_size = (crop[3], crop[2]) if crop else (raw_size[1], raw_size[0])

  body_T_cam = (pose_from_ssc(X_BODY_LB3, degrees=True) @ pose_from_ssc(x_lb3_c, degrees=True)
                @ np.linalg.inv(UP_FROM_RAW))
  cam_poses = body @ body_T_cam

  def load(i: int) -> np.ndarray:
    raw = _read_raw(files[i])
    if (raw.shape[1], raw.shape[0]) != raw_size:
      raise NcltFormatError(f"{files[i]}: image is {raw.shape[1]}x{raw.shape[0]}, the "
                            f"undistortion map {u2d_path} is {raw_size[0]}x{raw_size[1]}")
    return process_frame(raw, maps, crop)

  return converted.Session(
      name=converted.staged_name(session), source=session, image_files=files, times=times, K=K,
      image_size=out_size, cam_poses=cam_poses, load=load,
      inputs=(gt_path, k_path, x_path, u2d_path),
      params={"dataset": "nclt", "camera": CAMERA, "crop": list(crop) if crop else None,
              "x_body_lb3": list(X_BODY_LB3)})


def convert(root: str, staged_root: str, sessions, *, overwrite: bool = False,
            progress: bool = True) -> dict[str, str]:
  """Stages `sessions` (NCLT dates, '-' or '_') of `root` as KITTI-layout sequences."""
  if not os.path.isdir(root):
    raise NcltFormatError(f"{root}: not a folder (expected an NCLT root holding "
                          "<date>/lb3/Cam5, ground_truth/, cam_params/)")
  loaded = [load_session(root, s) for s in dict.fromkeys(sessions)]
  return converted.stage(staged_root, loaded, overwrite=overwrite, progress=progress)
