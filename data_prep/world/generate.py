"""Resumable, atomic generation of a synthetic KITTI root (`generate`), on a pool of workers.

Each sequence is rendered into ``sequences/.NN.partial`` and renamed to ``sequences/NN`` once
complete (with ``synthetic.json`` recording the parameters); complete sequences with the same
parameters are skipped on a rerun, an interrupted one resumes from its finished frames.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import time

import cv2
from tqdm import tqdm

from data_prep import kitti_layout
from data_prep.world.camera import IMAGE_SIZE, camera_matrices
from data_prep.world.city import World
from data_prep.world.drive import DEFAULT_FRAMES, REGIONS, SEQUENCES, make_trajectory
from data_prep.world.layout import calib_text, cam_poses, encode_png, poses_text, times_text
from data_prep.world.render import Renderer, render_image
from data_prep.world.style import get_style

# Bump when the world, the renderer or the trajectories change: recorded in synthetic.json so that
# caches written by an older generator are not mistaken for current ones.
GENERATOR_VERSION = 1

_PARAMS_FILE = "synthetic.json"
_MARKER = ".complete"
_CHUNK = 25  # frames per pool task


def _params(name: str, frames: int, seed: int, shake: bool, exposure: bool,
            image_size: tuple[int, int], style: str = "default") -> dict:
  return {"generator_version": GENERATOR_VERSION, "sequence": name, "frames": int(frames),
          "seed": int(seed), "shake": bool(shake), "exposure": bool(exposure),
          "image_size": [int(image_size[0]), int(image_size[1])], "style": str(style)}


def _read_params(seq_dir: str) -> dict | None:
  """The parameters recorded in `seq_dir`, None when unreadable.

  Folders written before styles existed record no style: they are the default look.
  """
  try:
    with open(os.path.join(seq_dir, _PARAMS_FILE)) as f:
      recorded = json.load(f)
  except (OSError, ValueError):
    return None
  if isinstance(recorded, dict):
    recorded.setdefault("style", "default")
  return recorded


def _is_complete(seq_dir: str, poses_path: str, params: dict) -> bool | dict:
  """True when `seq_dir` is complete with `params`; the recorded params when they differ."""
  recorded = _read_params(seq_dir)
  if recorded is None:
    return False
  if not os.path.isfile(os.path.join(seq_dir, _MARKER)) or not os.path.isfile(poses_path):
    return False
  return True if recorded == params else recorded


# ---------------------------------------------------------------------------------------------
# Workers (per-process caches of the world, the renderer and the trajectories).

_WORKER: dict = {}


def _worker_init():
  cv2.setNumThreads(1)  # one core per worker (the fps figure is per core)


def _scene(seed: int, image_size: tuple[int, int], style: str):
  key = (seed, tuple(image_size), style)
  if _WORKER.get("key") != key:
    world = World(seed, style)
    K = camera_matrices(image_size)["P2"][:, :3]
    _WORKER.update(key=key, world=world, renderer=Renderer(world, K, image_size), traj={})
  return _WORKER["renderer"]


def render_frames(task: dict) -> tuple[str, int, float]:
  """Renders frames task["frames"] of one sequence into task["dir"]/image_2 (one PNG each).

  Returns (sequence, frames rendered, CPU seconds of this process): frames per CPU-second is the
  per-core speed whatever else shares the machine.
  """
  p = task["params"]
  renderer = _scene(p["seed"], tuple(p["image_size"]), p["style"])
  tkey = (p["sequence"], p["frames"], p["shake"], p["exposure"])
  if tkey not in _WORKER["traj"]:
    traj = make_trajectory(renderer.world, p["sequence"], p["frames"], p["seed"], shake=p["shake"],
                           exposure=p["exposure"])
    _WORKER["traj"][tkey] = (traj, cam_poses(traj, tuple(p["image_size"]))[0])
  traj, cam2_to_world = _WORKER["traj"][tkey]
  image_dir = os.path.join(task["dir"], "image_2")
  start = time.process_time()
  for i in task["frames"]:
    image = render_image(renderer, cam2_to_world[i], traj.gain[i], p["seed"], int(p["sequence"]), i)
    png = encode_png(image, f"frame {i} of sequence {p['sequence']}")
    kitti_layout.write_atomic(os.path.join(image_dir, f"{i:06d}.png"), png)
  return p["sequence"], len(task["frames"]), time.process_time() - start


# ---------------------------------------------------------------------------------------------
# Generation.


def generate(out_dir: str, sequences=SEQUENCES, frames: int | None = None, seed: int = 0,
             workers: int = 2, progress: bool = True, *, shake: bool = False,
             exposure: bool = False, overwrite: bool = False, style: str = "default",
             _image_size: tuple[int, int] = IMAGE_SIZE) -> dict:
  """Writes the synthetic KITTI-layout root `out_dir`; returns a summary dict.

  `frames` None keeps `DEFAULT_FRAMES` per sequence. `style` names the look (a `STYLES` preset);
  it changes the images only, not the poses. Complete sequences generated with the same
  parameters are skipped; a complete sequence with different parameters is an error unless
  `overwrite`. An interrupted sequence lives in ``sequences/.NN.partial`` (invisible to the
  reader) and resumes from its finished frames. `_image_size` is for tests only.
  """
  get_style(style)  # unknown names fail before anything is written
  sequences = [str(s) for s in sequences]
  for name in sequences:
    if name not in REGIONS:
      raise ValueError(f"unknown synthetic sequence {name!r}; known: {sorted(REGIONS)}")
  seq_root = os.path.join(out_dir, "sequences")
  pose_root = os.path.join(out_dir, "poses")
  os.makedirs(seq_root, exist_ok=True)
  os.makedirs(pose_root, exist_ok=True)

  jobs, skipped = {}, []
  for name in sequences:
    n = int(frames if frames else DEFAULT_FRAMES[name])
    if n < 2:
      raise ValueError(f"frames: expected >= 2 per sequence, got {n}")
    job = _prepare(seq_root, pose_root, _params(name, n, seed, shake, exposure, _image_size, style),
                   overwrite)
    if job is None:
      skipped.append(name)
    else:
      jobs[name] = job

  tasks = [dict(params=j["params"], dir=j["partial"], frames=j["todo"][k:k + _CHUNK])
           for j in jobs.values() for k in range(0, len(j["todo"]), _CHUNK)]
  total_frames = sum(len(t["frames"]) for t in tasks)
  busy = 0.0
  wall0 = time.perf_counter()
  bar = tqdm(total=total_frames, unit="frame", desc="synthetic", dynamic_ncols=True) \
      if progress else None

  def finished(name, count, seconds):
    nonlocal busy
    busy += seconds
    if bar is not None:
      bar.update(count)
    jobs[name]["left"] -= count
    if jobs[name]["left"] == 0:
      _finalise(jobs[name], pose_root, seed, shake, exposure, _image_size)

  for name, j in jobs.items():  # sequences whose frames were all rendered before an interruption
    if j["left"] == 0:
      _finalise(j, pose_root, seed, shake, exposure, _image_size)
  if tasks:
    _run(tasks, workers, finished)
  if bar is not None:
    bar.close()
  wall = time.perf_counter() - wall0
  summary = {"out_dir": out_dir, "generated": sorted(jobs), "skipped": skipped,
             "frames_rendered": total_frames, "wall_s": wall,
             "fps_per_core": total_frames / busy if busy > 0 else float("nan"),
             "fps_wall": total_frames / wall if wall > 0 and total_frames else float("nan")}
  return summary


def _prepare(seq_root: str, pose_root: str, params: dict, overwrite: bool) -> dict | None:
  """The job of one sequence (its partial folder made or resumed), None when already complete."""
  name, n = params["sequence"], params["frames"]
  final = os.path.join(seq_root, name)
  state = _is_complete(final, os.path.join(pose_root, f"{name}.txt"), params)
  if state is True:
    return None
  if isinstance(state, dict) and not overwrite:
    raise ValueError(f"{final}: already generated with {state}, requested {params}; use another "
                     "--out, delete it, or pass overwrite=True")
  if os.path.isdir(final) and not os.path.isfile(os.path.join(final, _PARAMS_FILE)):
    # Never replace a sequence this generator did not write (e.g. a real KITTI root).
    raise ValueError(f"{final}: exists and was not written by data_prep.synthetic (no "
                     f"{_PARAMS_FILE}); refusing to replace it; use another --out")
  partial = os.path.join(seq_root, f".{name}.partial")
  reuse = _read_params(partial) == params
  if not reuse:
    shutil.rmtree(partial, ignore_errors=True)
    os.makedirs(os.path.join(partial, "image_2"))
    kitti_layout.write_atomic(os.path.join(partial, _PARAMS_FILE), json.dumps(params, indent=1))
  done = {f for f in os.listdir(os.path.join(partial, "image_2")) if f.endswith(".png")}
  todo = [i for i in range(n) if f"{i:06d}.png" not in done]
  return dict(params=params, partial=partial, final=final, todo=todo, left=len(todo))


def _run(tasks: list[dict], workers: int, finished) -> None:
  """Renders `tasks` in this process (`workers` <= 1) or on a spawn pool; `finished(*result)`."""
  if workers <= 1:
    for task in tasks:
      finished(*render_frames(task))
  else:
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init) as pool:
      for result in pool.imap_unordered(render_frames, tasks):
        finished(*result)


def _finalise(job: dict, pose_root: str, seed: int, shake: bool, exposure: bool,
              image_size: tuple[int, int]) -> None:
  """Writes calib/times/poses, then renames the partial folder into place (the commit point)."""
  p = job["params"]
  name, n = p["sequence"], p["frames"]
  partial, final = job["partial"], job["final"]
  pngs = [f for f in os.listdir(os.path.join(partial, "image_2")) if f.endswith(".png")]
  if len(pngs) != n:
    raise RuntimeError(f"{partial}: {len(pngs)} frames rendered, expected {n}")
  traj = make_trajectory(World(seed), name, n, seed, shake=shake, exposure=exposure)  # any style
  _, cam0 = cam_poses(traj, image_size)
  kitti_layout.write_atomic(os.path.join(partial, "calib.txt"), calib_text(image_size))
  kitti_layout.write_atomic(os.path.join(partial, "times.txt"), times_text(n))
  kitti_layout.write_atomic(os.path.join(pose_root, f"{name}.txt"), poses_text(cam0))
  kitti_layout.write_atomic(os.path.join(partial, _MARKER), "")
  if os.path.isdir(final):
    shutil.rmtree(final)
  os.replace(partial, final)
