"""`python -m experiments.predict`: a trained model on a folder of frames or a video -> trajectory.

  python -m experiments.predict --checkpoint runs/smoke --images seqs/09/image_2 \
      --calib seqs/09/calib.txt --out traj.txt

Frames (PNG/JPEG sorted by name, or a video read through OpenCV) are resized and K follows them
exactly as in training; each frame is encoded once, each consecutive pair decoded, the poses
chained from identity. The trajectory file is streamed: one line per frame, flushed as it comes
(`tail -f` shows it), so it is written under its own name, not renamed into place; the PNG
(`<out>.png`) is written at the end through a temporary name. KITTI lines are camera-0 poses when
--calib is a KITTI calib.txt (like `experiments.kitti`'s evaluation files), else the camera's.
Never imports TensorFlow. Exit code 2 with a one-line `error:` for bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Iterator, Sequence

from bevodom_jax import allocator  # noqa: E402  (sets XLA flags before JAX starts; no JAX import)

if __name__ == "__main__":
  allocator.reexec_with_tuned_malloc()  # glibc reads its malloc tunables at exec only

import cv2
import jax
import numpy as np
from tqdm import tqdm

from bevodom_jax import config as config_lib
from bevodom_jax.eval import plots
from bevodom_jax.eval import predict as predict_lib
from bevodom_jax.eval import trajectory_io
from data_prep import kitti_layout
from experiments.configs import kitti as presets

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
PredictError = predict_lib.PredictError


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.predict", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True,
                 help="a training workdir, its checkpoints/ (or one step) folder, or an export")
  p.add_argument("--images", required=True, help="a folder of PNG/JPEG frames or a video file")
  p.add_argument("--calib", required=True, help="a KITTI calib.txt or a 3x3 K text file")
  p.add_argument("--calib-key", default="P2", help="the calib.txt matrix to use (default P2)")
  p.add_argument("--height", type=float, default=None,
                 help="camera height above the road, m (default: the model's training rig)")
  p.add_argument("--cam-to-ego-rotation", default="", metavar="R00,R01,...,R22",
                 help="camera-to-ego rotation, 9 numbers row-major (default: KITTI's rig, camera "
                      "x right / y down / z forward -> ego x forward / y left / z up)")
  p.add_argument("--out", default="traj.txt", help="trajectory file (default traj.txt)")
  p.add_argument("--format", choices=("kitti", "tum"), default="kitti")
  p.add_argument("--stride", type=int, default=1, help="use every N-th frame (default 1)")
  p.add_argument("--start", type=int, default=0, help="first frame index (default 0)")
  p.add_argument("--end", type=int, default=None, help="stop before this frame index")
  p.add_argument("--fps", type=float, default=10.0,
                 help="frame rate for TUM timestamps of a folder without times.txt (default 10)")
  p.add_argument("--fps-only", action="store_true", help="measure frames/s; write no files")
  p.add_argument("--config", default="", choices=("",) + presets.PRESETS,
                 help="check the model against this preset (default: the config saved with it)")
  p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                 help="config override on --config (repeatable)")
  return p.parse_args(argv)


def _frames(source: str, start: int, end: int | None, stride: int
            ) -> tuple[int, Iterator[tuple[int, str, np.ndarray]], np.ndarray | None]:
  """(frame count, iterator of (index, name, u8 RGB frame), per-index times or None)."""
  if stride < 1 or start < 0 or (end is not None and end <= start):
    raise PredictError(f"--stride {stride} --start {start} --end {end}: expected stride >= 1, "
                       "0 <= start < end")
  if os.path.isdir(source):
    names = sorted(n for n in os.listdir(source) if n.lower().endswith(IMAGE_EXTS))
    if not names:
      raise PredictError(f"--images {source}: no PNG/JPEG frames in this folder")
    indices = list(range(start, len(names) if end is None else min(end, len(names)), stride))
    times_path = os.path.join(os.path.dirname(os.path.abspath(source)), "times.txt")
    times = None
    if os.path.isfile(times_path):
      try:
        times = kitti_layout.read_times(times_path)
      except kitti_layout.KittiFormatError:
        times = None
      if times is not None and len(times) != len(names):
        times = None

    def read():
      for i in indices:
        path = os.path.join(source, names[i])
        try:
          yield i, path, kitti_layout.load_image_rgb(path)
        except kitti_layout.KittiFormatError as e:
          raise PredictError(f"unreadable image {e}") from None

    return len(indices), read(), times
  if not os.path.isfile(source):
    raise PredictError(f"--images {source}: no such folder or video file")
  cap = cv2.VideoCapture(source)
  if not cap.isOpened():
    raise PredictError(f"--images {source}: OpenCV cannot open this video")
  total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or 0
  stop = total if end is None else min(end, total) if total else end
  count = len(range(start, stop, stride)) if stop else 0

  def read_video():
    i = 0
    try:
      while end is None or i < end:
        ok, bgr = cap.read()
        if not ok:
          break
        if i >= start and (i - start) % stride == 0:
          yield i, f"{source}#{i}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        i += 1
    finally:
      cap.release()

  return count, read_video(), None


def _writer(path: str, fmt: str):
  try:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    f = open(path, "w")
  except OSError as e:
    raise PredictError(f"--out {path}: cannot write ({e.strerror})") from None

  def write(pose: np.ndarray, stamp: float):
    if fmt == "kitti":
      f.write(" ".join(f"{v:.9e}" for v in pose[:3, :4].reshape(-1)) + "\n")
    else:
      q = trajectory_io.rotation_to_quaternion(pose[:3, :3])
      f.write(" ".join(f"{v:.9f}" for v in (stamp, *pose[:3, 3], *q)) + "\n")
    f.flush()

  return f, write


def _resolve_config(args: argparse.Namespace) -> config_lib.Config | None:
  if not args.config:
    if args.overrides:
      raise PredictError("--set needs --config")
    return None
  try:
    return config_lib.apply_overrides(presets.get_config(args.config), args.overrides)
  except ValueError as e:
    raise PredictError(f"--set: {e}") from None


def _rotation(text: str) -> np.ndarray | None:
  if not text:
    return None
  try:
    values = np.array([float(v) for v in text.split(",")], np.float64)
  except ValueError:
    values = np.zeros(0)
  if values.size != 9:
    raise PredictError(f"--cam-to-ego-rotation {text!r}: expected 9 comma-separated numbers")
  rot = values.reshape(3, 3)
  if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-4 or np.linalg.det(rot) < 0:
    raise PredictError(f"--cam-to-ego-rotation {text!r}: not a rotation (R R^T != I or det < 0)")
  return rot


def run(args: argparse.Namespace) -> dict:
  """Runs the command; returns {"frames", "poses", "fps", "model_fps", "out"} (frames/s after
  the first frame, which compiles)."""
  K_raw, cam_offset = predict_lib.read_intrinsics(args.calib, args.calib_key)
  count, frames, times = _frames(args.images, args.start, args.end, args.stride)
  cfg, variables = predict_lib.load_model(args.checkpoint, _resolve_config(args))
  cam_to_ego, warnings = predict_lib.rig_cam_to_ego(cfg, args.height,
                                                   _rotation(args.cam_to_ego_rotation))
  for w in warnings:
    print(f"warning: {w}", file=sys.stderr)
  image_hw = tuple(cfg.data.image_hw)
  image_rows = tuple(getattr(cfg.data, "image_rows", (0.0, 1.0)))
  # The output's camera-0 convention of the evaluation (KITTI calib) or the camera itself.
  to_out = np.eye(4)
  to_out[:3, 3] = cam_offset
  to_cam = np.linalg.inv(to_out) @ np.linalg.inv(cam_to_ego)
  from_cam = cam_to_ego @ to_out

  predictor, out, write = None, None, None
  pose, track, first_size = np.eye(4), [np.zeros(2)], None
  model_s, n = 0.0, 0
  if not args.fps_only:
    out, write = _writer(args.out, args.format)
  t_first = 0.0
  try:
    bar = tqdm(frames, total=count, unit="frame", desc="predict")
    for index, name, rgb in bar:
      h, w = rgb.shape[:2]
      if first_size is None:
        first_size = (w, h)
        predict_lib.check_intrinsics(K_raw, first_size, f"--calib {args.calib}")
      elif (w, h) != first_size:
        raise PredictError(f"{name}: frame is {w}x{h}, the first was {first_size[0]}x"
                           f"{first_size[1]} (one calibration for frames of one size)")
      image, K = predict_lib.network_input(rgb, K_raw, image_hw, image_rows)
      if predictor is None:
        predictor = predict_lib.StreamPredictor(cfg, variables, K, cam_to_ego)
      t0 = time.perf_counter()
      rel = predictor.push(predict_lib.normalize_image(image))
      if n:
        model_s += time.perf_counter() - t0
      else:
        t_first = time.perf_counter()  # the first frame's time is mostly compilation
      n += 1
      if rel is not None:
        pose = predict_lib.chain_step(pose, rel)
        track.append(pose[:2, 3].copy())
      if write is not None:
        stamp = times[index] if times is not None else index / args.fps
        write(to_cam @ pose @ from_cam, stamp)
  finally:
    if out is not None:
      out.close()
  if n == 0:
    raise PredictError(f"--images {args.images}: no frames in --start {args.start} --end "
                       f"{args.end}")
  if not args.fps_only:
    plots.plot_trajectories(os.path.splitext(args.out)[0] + ".png",
                            {"BEV-ODOM": np.stack(track)}, None,
                            f"{args.images}: ground plane (ego x, y), m")
  elapsed = time.perf_counter() - t_first
  return {"frames": n, "poses": n, "fps": (n - 1) / elapsed if n > 1 else float("nan"),
          "model_fps": (n - 1) / model_s if model_s > 0 else float("nan"),
          "out": None if args.fps_only else os.path.abspath(args.out)}


def _print_result(result: dict, fmt: str) -> None:
  print(f"{result['frames']} frames: {result['fps']:.1f} frames/s end to end incl. decode, model "
        f"only {result['model_fps']:.1f} frames/s (after the first frame, which compiles; "
        f"{jax.devices()[0].platform})")
  if result["out"]:
    print(f"trajectory: {result['out']} ({fmt}), plot: "
          f"{os.path.splitext(result['out'])[0] + '.png'}")


def main(argv: Sequence[str] | None = None) -> int:
  args = parse_args(argv)
  try:
    _print_result(run(args), args.format)
  except PredictError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
