"""The synthetic world written in the NCLT and Oxford RobotCar layouts (``--layout nclt|oxford``).

The drive is rendered once in the KITTI layout (`generate.generate`, into ``<out>/.kitti/``, kept
so that a rerun resumes and the tests can compare against it); each sequence is then written as
a session of the other dataset, in its folder layout and file formats (docs/datasets.md), so that
`data_prep.nclt` / `data_prep.oxford` read back the same frames and the same relative motions:

- NCLT: ``<date>/lb3/Cam5/<utime>.tiff`` (the upright frame rotated 90 degrees counter-clockwise,
  as the sideways Ladybug3 camera records it), ``ground_truth/groundtruth_<date>.csv`` (body poses,
  NED, at the frame times and half-way between them), ``cam_params/{K_cam5.csv, x_lb3_c5.csv,
  U2D_Cam5_<W>X<H>.txt}`` (an identity undistortion map: the renderer has no lens distortion).
- Oxford: ``<session>/mono_rear/<timestamp>.png`` (RGGB Bayer mosaics), ``mono_rear.timestamps``,
  ``gps/ins.csv`` (INS poses at the frame times and half-way), ``models/mono_rear.txt`` + an
  identity ``mono_rear_distortion_lut.bin``, ``extrinsics/{mono_rear, ins}.txt``. The synthetic
  ``mono_rear`` looks *forwards* (its extrinsic has yaw 0; the real one has yaw ~ pi), so that
  the drive is the KITTI one.

Images keep the rendered size (the readers accept any size; the real ones are 1616 x 1232 and
1024 x 1024). Sequence -> session names: `NCLT_SESSIONS`, `OXFORD_SESSIONS`.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

from data_prep import converted
from data_prep import kitti_layout
from data_prep import nclt
from data_prep import oxford
from data_prep.world.camera import FRAME_RATE_HZ

# Synthetic sequence -> session: the paper's train sessions <- 00-02, its test session <- 10
# (10 drives from its first frame, 09 starts standing still: a short fixture of 09 would hardly
# move), one extra test session <- 09.
NCLT_SESSIONS = {"00": "2012-01-08", "01": "2012-02-04", "02": "2013-04-05", "10": "2012-03-17",
                 "09": "2012-02-02"}
OXFORD_SESSIONS = {"00": "2019-01-11-13-24-51", "01": "2019-01-14-14-15-12",
                   "02": "2019-01-15-14-24-38", "10": "2019-01-15-13-06-37",
                   "09": "2019-01-11-12-26-55"}
SESSIONS = {"nclt": NCLT_SESSIONS, "oxford": OXFORD_SESSIONS}
KITTI_SUBDIR = ".kitti"
LAYOUT_VERSION = 1

# Optical camera (x right, y down, z forward) -> a NED-like body / camera frame (x fwd, y right,
# z down): F @ CAM_TO_EGO (`converted.flu_to_ned`); also the RobotCar G_camera_image.
OPTICAL_TO_NED = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])
# NCLT: the upright Cam 5 in the body frame (1.23 m above the body origin, like the real rig).
NCLT_BODY_T_CAM = OPTICAL_TO_NED.copy()
NCLT_BODY_T_CAM[:3, 3] = (0.035, 0.002, -1.23)
NCLT_WORLD = converted.pose_from_xyzrpy([12.0, -30.0, 0.5, 0.0, 0.0, 1.1])
NCLT_T0_US = 1326030000000000  # 2012-01-08 (a plausible utime)
# Oxford: vehicle <- camera (forward-looking here) and vehicle <- INS (the SDK's ins.txt values).
OXFORD_CAM_EXTRINSIC = (1.0, 0.09, -1.2, 0.0, 0.0, 0.0)
OXFORD_INS_EXTRINSIC = (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050)
OXFORD_WORLD = converted.pose_from_xyzrpy([5735400.0, 620000.0, -100.0, 0.0, 0.0, -0.6])
OXFORD_T0_US = 1547213091000000  # 2019-01-11 13:24:51


def session_name(layout: str, sequence: str) -> str:
  table = SESSIONS[layout]
  if sequence in table.values():
    return sequence
  if sequence not in table:
    raise ValueError(f"--layout {layout}: synthetic sequence {sequence!r} has no session name; "
                     f"known: {', '.join(f'{k} ({v})' for k, v in table.items())}")
  return table[sequence]


def sequence_of(layout: str, name: str) -> str:
  """The synthetic sequence ("00") of a session name or sequence name."""
  for seq, session in SESSIONS[layout].items():
    if name in (seq, session, converted.staged_name(session)):
      return seq
  raise ValueError(f"--layout {layout}: unknown sequence or session {name!r}; known: "
                   f"{', '.join(f'{k} ({v})' for k, v in SESSIONS[layout].items())}")


def camera_poses_ned(seq: kitti_layout.Sequence, world: np.ndarray) -> np.ndarray:
  """f64[N, 4, 4] optical camera -> NED world of a KITTI-layout sequence: ``W F E F (F C)``."""
  return world @ converted.flu_to_ned(seq.ego_poses()) @ OPTICAL_TO_NED


def _frame_times_us(n: int, t0: int) -> np.ndarray:
  return t0 + np.round(np.arange(n) * 1e6 / FRAME_RATE_HZ).astype(np.int64)


def _with_midpoints(times_us: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Poses at the frame times and half-way between them (interpolated: more rows than frames)."""
  mid = (times_us[:-1] + times_us[1:]) // 2
  all_t = np.sort(np.concatenate([times_us, mid]))
  return all_t, converted.interpolate_poses(times_us * 1e-6, poses, all_t * 1e-6)


def _rgb(path: str) -> np.ndarray:
  return kitti_layout.load_image_rgb(path)


def _encode(ext: str, image: np.ndarray, what: str) -> bytes:
  ok, data = cv2.imencode(ext, image)
  if not ok:
    raise RuntimeError(f"encoding {what} failed")
  return data.tobytes()


def write_nclt_session(out: str, seq: kitti_layout.Sequence, session: str) -> None:
  n = seq.num_frames
  t_us = _frame_times_us(n, NCLT_T0_US)
  cam = camera_poses_ned(seq, NCLT_WORLD)
  body = cam @ np.linalg.inv(NCLT_BODY_T_CAM)
  image_dir = os.path.join(out, session, "lb3", f"Cam{nclt.CAMERA}")
  os.makedirs(image_dir, exist_ok=True)
  for i in range(n):
    raw = cv2.rotate(_rgb(seq.image_paths[i]), cv2.ROTATE_90_COUNTERCLOCKWISE)
    kitti_layout.write_atomic(os.path.join(image_dir, f"{t_us[i]}.tiff"),
                              _encode(".tiff", cv2.cvtColor(raw, cv2.COLOR_RGB2BGR), "a TIFF"))
  gt_t, gt = _with_midpoints(t_us, body)
  v = converted.xyzrpy_from_pose(gt)
  gt_dir = os.path.join(out, "ground_truth")
  os.makedirs(gt_dir, exist_ok=True)
  kitti_layout.write_atomic(
      os.path.join(gt_dir, f"groundtruth_{session}.csv"),
      "".join(f"{t}," + ",".join(f"{x:.10f}" for x in row) + "\n" for t, row in zip(gt_t, v)))

  w, h = seq.image_size  # upright; the raw image is h x w (W x H)
  K = seq.K
  K_raw = np.array([[K[1, 1], 0.0, K[1, 2]], [0.0, K[0, 0], w - 1 - K[0, 2]], [0.0, 0.0, 1.0]])
  params = os.path.join(out, "cam_params")
  os.makedirs(params, exist_ok=True)
  kitti_layout.write_atomic(os.path.join(params, f"K_cam{nclt.CAMERA}.csv"),
                            "".join(",".join(f"{x:.10f}" for x in r) + "\n" for r in K_raw))
  lb3_T_c = (np.linalg.inv(nclt.pose_from_ssc(nclt.X_BODY_LB3, degrees=True)) @ NCLT_BODY_T_CAM
             @ nclt.UP_FROM_RAW)
  x = converted.xyzrpy_from_pose(lb3_T_c)
  x[3:] = np.degrees(x[3:])
  kitti_layout.write_atomic(os.path.join(params, f"x_lb3_c{nclt.CAMERA}.csv"),
                            ",".join(f"{v:.12f}" for v in x) + "\n")
  rw, rh = h, w
  u2d = os.path.join(params, f"U2D_Cam{nclt.CAMERA}_{rw}X{rh}.txt")
  if not os.path.isfile(u2d):
    rows = [f"width/cols = {rw} , height/rows = {rh}\n"]
    rows += [f"{r} {c} {r}.000000 {c}.000000\n" for r in range(rh) for c in range(rw)]
    kitti_layout.write_atomic(u2d, "".join(rows))


def mosaic_rggb(rgb: np.ndarray) -> np.ndarray:
  """u8[H, W] RGGB Bayer mosaic of a u8[H, W, 3] RGB image (what the camera records)."""
  raw = np.empty(rgb.shape[:2], np.uint8)
  raw[0::2, 0::2] = rgb[0::2, 0::2, 0]
  raw[0::2, 1::2] = rgb[0::2, 1::2, 1]
  raw[1::2, 0::2] = rgb[1::2, 0::2, 1]
  raw[1::2, 1::2] = rgb[1::2, 1::2, 2]
  return raw


def write_oxford_session(out: str, seq: kitti_layout.Sequence, session: str) -> None:
  n = seq.num_frames
  t_us = _frame_times_us(n, OXFORD_T0_US)
  cam = camera_poses_ned(seq, OXFORD_WORLD)
  vehicle_T_cam = converted.pose_from_xyzrpy(OXFORD_CAM_EXTRINSIC)
  vehicle_T_ins = converted.pose_from_xyzrpy(OXFORD_INS_EXTRINSIC)
  ins = cam @ np.linalg.inv(OPTICAL_TO_NED) @ np.linalg.inv(vehicle_T_cam) @ vehicle_T_ins
  base = os.path.join(out, session)
  image_dir = os.path.join(base, oxford.CAMERA)
  os.makedirs(image_dir, exist_ok=True)
  for i in range(n):
    kitti_layout.write_atomic(os.path.join(image_dir, f"{t_us[i]}.png"),
                              _encode(".png", mosaic_rggb(_rgb(seq.image_paths[i])), "a PNG"))
  kitti_layout.write_atomic(os.path.join(base, f"{oxford.CAMERA}.timestamps"),
                            "".join(f"{t} 1\n" for t in t_us))
  ins_t, ins_poses = _with_midpoints(t_us, ins)
  v = converted.xyzrpy_from_pose(ins_poses)
  lines = ["timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
           "velocity_north,velocity_east,velocity_down,roll,pitch,yaw\n"]
  for t, r in zip(ins_t, v):
    lines.append(f"{t},INS_SOLUTION_GOOD,51.760,-1.261,{-r[2]:.6f},{r[0]:.6f},{r[1]:.6f},"
                 f"{r[2]:.6f},30U,0.0,0.0,0.0,{r[3]:.10f},{r[4]:.10f},{r[5]:.10f}\n")
  os.makedirs(os.path.join(base, "gps"), exist_ok=True)
  kitti_layout.write_atomic(os.path.join(base, "gps", "ins.csv"), "".join(lines))

  models, extr = os.path.join(out, "models"), os.path.join(out, "extrinsics")
  os.makedirs(models, exist_ok=True)
  os.makedirs(extr, exist_ok=True)
  K = seq.K
  G = OPTICAL_TO_NED
  kitti_layout.write_atomic(
      os.path.join(models, f"{oxford.CAMERA}.txt"),
      f"{K[0, 0]:.6f} {K[1, 1]:.6f} {K[0, 2]:.6f} {K[1, 2]:.6f}\n"
      + "".join(" ".join(f"{x:.6f}" for x in row) + "\n" for row in G))
  w, h = seq.image_size
  ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
  kitti_layout.write_atomic(os.path.join(models, f"{oxford.CAMERA}_distortion_lut.bin"),
                            np.stack([xs.ravel(), ys.ravel()]).tobytes())
  for name, values in ((f"{oxford.CAMERA}.txt", OXFORD_CAM_EXTRINSIC),
                       ("ins.txt", OXFORD_INS_EXTRINSIC)):
    kitti_layout.write_atomic(os.path.join(extr, name), " ".join(f"{x:g}" for x in values) + "\n")


_WRITERS = {"nclt": write_nclt_session, "oxford": write_oxford_session}


def generate_layout(layout: str, out_dir: str, sequences, frames: int | None = None,
                    seed: int = 0, workers: int = 2, progress: bool = True,
                    **generate_kw) -> dict:
  """Renders `sequences` (synthetic numbers or session names) and writes them in `layout`.

  Returns the KITTI generation summary plus "sessions" (sequence -> session) and "kitti_root".
  A session already written from the same rendered sequence is kept.
  """
  from data_prep.world import generate as generate_lib  # noqa: PLC0415 (heavy; keep import cheap)

  if layout not in _WRITERS:
    raise ValueError(f"unknown layout {layout!r}; expected kitti, nclt or oxford")
  names = [sequence_of(layout, s) for s in sequences]
  kitti_root = os.path.join(out_dir, KITTI_SUBDIR)
  summary = generate_lib.generate(kitti_root, names, frames, seed, workers, progress,
                                  **generate_kw)
  sessions = {}
  for name in names:
    session = session_name(layout, name)
    sessions[name] = session
    seq = kitti_layout.load_sequence(kitti_root, name, require_poses=True)
    with open(os.path.join(kitti_root, "sequences", name, "synthetic.json")) as f:
      record = {"layout": layout, "layout_version": LAYOUT_VERSION, "render": json.load(f)}
    marker = os.path.join(out_dir, f".{layout}-{session}.json")
    try:
      with open(marker) as f:
        if json.load(f) == record:
          continue
    except (OSError, ValueError):
      pass
    _WRITERS[layout](out_dir, seq, session)
    kitti_layout.write_atomic(marker, json.dumps(record, indent=1))
  summary.update(sessions=sessions, kitti_root=kitti_root)
  return summary
