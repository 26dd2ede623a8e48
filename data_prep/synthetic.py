"""A seeded procedural city rendered into the exact KITTI odometry layout.

``python -m data_prep.synthetic --out DIR [--sequences 00,01,...] [--frames N] [--seed S]
[--workers W] [--shake] [--exposure] [--style NAME]`` writes ``DIR/sequences/NN/{image_2/
NNNNNN.png, calib.txt, times.txt}`` and ``DIR/poses/NN.txt`` (camera-0 poses, KITTI convention:
the first camera-0 frame is the world frame), readable by `data_prep.kitti_layout.load_sequence`;
``--benchmark N`` only times N frames on one core.

The world lives in `data_prep.world` (style, textures, city, camera, drive, render, layout,
generate: see its docstring); this module is the command line and keeps the names that other
code imports from `data_prep.synthetic`.
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2

from data_prep.world.camera import (CAMERA_HEIGHT_M, CX, CY, FRAME_RATE_HZ, FX, FY, IMAGE_SIZE,
                                    P1_COLUMN, P2_COLUMN, P3_COLUMN, TR_VELO_TO_CAM,
                                    camera_matrices)
from data_prep.world.city import (BUILDING, CANOPY, CAR, FLAT, LANE_EDGE_M, LANE_OFFSET_M, POLE,
                                  ROAD_HALF_M, SIDEWALK_M, TRUNK, Boxes, World, make_box)
from data_prep.world.drive import (DEFAULT_FRAMES, MIN_TEST_PATH_M, REGIONS, SEQUENCES,
                                   TEST_SEQUENCES, TRAIN_SEQUENCES, Trajectory, make_trajectory,
                                   path_length)
from data_prep.world.generate import GENERATOR_VERSION, _is_complete, _params, generate
from data_prep.world.layout import calib_text, cam_poses, encode_png, poses_text, times_text
from data_prep.world.render import Renderer, render_image
from data_prep.world.style import STYLES, Style, get_style

__all__ = [
    "BUILDING", "CAMERA_HEIGHT_M", "CANOPY", "CAR", "CX", "CY", "DEFAULT_FRAMES", "FLAT",
    "FRAME_RATE_HZ", "FX", "FY", "GENERATOR_VERSION", "IMAGE_SIZE", "LANE_EDGE_M",
    "LANE_OFFSET_M", "MIN_TEST_PATH_M", "P1_COLUMN", "P2_COLUMN", "P3_COLUMN", "POLE", "REGIONS",
    "ROAD_HALF_M", "SEQUENCES", "SIDEWALK_M", "STYLES", "TEST_SEQUENCES", "TRAIN_SEQUENCES",
    "TRUNK", "TR_VELO_TO_CAM", "Boxes", "Renderer", "Style", "Trajectory", "World", "benchmark",
    "calib_text", "cam_poses", "camera_matrices", "generate", "get_style", "main", "make_box",
    "make_trajectory", "path_length", "poses_text", "render_image", "times_text",
    "_is_complete", "_params",  # (tests)
]


def benchmark(frames: int = 20, seed: int = 0, image_size: tuple[int, int] = IMAGE_SIZE,
              style: str = "default") -> dict:
  """Renders `frames` frames of sequence 00 on this core (single-threaded OpenCV); timings."""
  cv2.setNumThreads(1)
  world = World(seed, style)
  renderer = Renderer(world, camera_matrices(image_size)["P2"][:, :3], image_size)
  traj = make_trajectory(world, "00", max(frames, 2), seed)
  cam2, _ = cam_poses(traj, image_size)
  render_image(renderer, cam2[0], 1.0, seed, 0, 0)  # warm the block cache
  t_render = t_png = 0.0
  wall0, cpu0 = time.perf_counter(), time.process_time()
  for i in range(frames):
    t0 = time.process_time()
    image = render_image(renderer, cam2[i], traj.gain[i], seed, 0, i)
    t1 = time.process_time()
    encode_png(image)
    t_png += time.process_time() - t1
    t_render += t1 - t0
  wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
  return {"frames": frames, "render_ms": 1e3 * t_render / frames, "png_ms": 1e3 * t_png / frames,
          "fps_per_core": frames / cpu, "fps_wall": frames / wall}


def _parse_size(text: str) -> tuple[int, int]:
  w, _, h = text.lower().partition("x")
  return int(w), int(h)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m data_prep.synthetic", description=__doc__.split("\n")[0])
  parser.add_argument("--out", help="KITTI root to write (sequences/, poses/)")
  parser.add_argument("--layout", default="kitti", choices=("kitti", "nclt", "oxford"),
                      help="folder layout and file formats to write (default kitti; nclt / "
                      "oxford: data_prep/world/layout_datasets.py, docs/datasets.md)")
  parser.add_argument("--sequences", default=",".join(SEQUENCES),
                      help="comma-separated sequence names (default: 00-10)")
  parser.add_argument("--frames", type=int, default=0,
                      help="frames per sequence (default 0: DEFAULT_FRAMES per sequence)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--workers", type=int, default=2)
  parser.add_argument("--shake", action="store_true", help="NCLT-like pitch/roll vibration")
  parser.add_argument("--exposure", action="store_true", help="frame-to-frame exposure gain changes")
  parser.add_argument("--style", default="default", choices=sorted(STYLES), metavar="NAME",
                      help=f"look of the world, one of {', '.join(sorted(STYLES))} (default: "
                      "default); the poses do not depend on it")
  parser.add_argument("--overwrite", action="store_true",
                      help="regenerate sequences recorded with other parameters")
  parser.add_argument("--benchmark", type=int, default=0, metavar="N",
                      help="only time N frames on one core and print frames/s")
  parser.add_argument("--image-size", type=_parse_size, default=IMAGE_SIZE, help=argparse.SUPPRESS)
  parser.add_argument("--no-progress", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if not args.benchmark and not args.out:
    parser.error("--out is required (or --benchmark N)")
  if args.benchmark:
    stats = benchmark(args.benchmark, args.seed, args.image_size, args.style)
    print(f"benchmark {args.image_size[0]}x{args.image_size[1]}: render {stats['render_ms']:.1f} ms "
          f"+ png {stats['png_ms']:.1f} ms CPU per frame = {stats['fps_per_core']:.1f} frames/s per "
          f"core (CPU time; {stats['fps_wall']:.1f} frames/s wall on this machine)")
    return 0
  names = [s.strip() for s in args.sequences.split(",") if s.strip()]
  if args.layout != "kitti":
    from data_prep.world import layout_datasets  # noqa: PLC0415
    if args.sequences == ",".join(SEQUENCES):  # the default: every sequence with a session name
      names = list(layout_datasets.SESSIONS[args.layout])
    try:
      summary = layout_datasets.generate_layout(
          args.layout, args.out, names, args.frames or None, args.seed, args.workers,
          progress=not args.no_progress, shake=args.shake, exposure=args.exposure,
          overwrite=args.overwrite, style=args.style, _image_size=args.image_size)
    except ValueError as e:
      parser.error(str(e))
    print(f"synthetic {args.layout} root {args.out}: sessions "
          + ", ".join(f"{v} (sequence {k})" for k, v in summary["sessions"].items())
          + f"; rendered {summary['frames_rendered']} frames in {summary['wall_s']:.1f} s "
          f"({args.image_size[0]}x{args.image_size[1]})")
    return 0
  summary = generate(args.out, names, args.frames or None, args.seed, args.workers,
                     progress=not args.no_progress, shake=args.shake, exposure=args.exposure,
                     overwrite=args.overwrite, style=args.style, _image_size=args.image_size)
  print(f"synthetic KITTI root {args.out}: generated {summary['generated'] or 'nothing'}, "
        f"skipped (complete) {summary['skipped'] or 'none'}; {summary['frames_rendered']} frames "
        f"in {summary['wall_s']:.1f} s = {summary['fps_wall']:.1f} frames/s wall, "
        f"{summary['fps_per_core']:.1f} frames/s per core "
        f"({args.image_size[0]}x{args.image_size[1]})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
