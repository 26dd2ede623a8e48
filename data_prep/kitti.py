"""Builds the TFRecord frame dataset from a KITTI-odometry-layout folder.

  python -m data_prep.kitti --kitti-root /data/kitti --out /data/kitti-tfrecords
  python -m data_prep.kitti --kitti-root /data/kitti --out DIR --sequences 00,01,09,10
  python -m data_prep.kitti --benchmark --out DIR      # tf.data examples/s at data.image_hw

Input layout (read by `data_prep.kitti_layout`): `<root>/sequences/XX/{image_2/*.png, calib.txt,
times.txt}` and `<root>/poses/XX.txt`. Output (`--out`): one split per sequence,
`<seq>-00000-of-000NN.tfrecord` shards (frames contiguous and in order, each frame stored once) +
`manifest.json` (written last). The build is resumable: rerun the same command after an
interruption and finished shards are kept (checked against their recorded plan, size and source
fingerprint). Layout of a record: `bevodom_jax.data.example_spec`.

  python -m data_prep.kitti --kitti-root /data/kitti --cache-dir runs/cache --sequences 00,01

`--cache-dir` builds the per-sequence cache instead (`build_cache`: one such folder per sequence,
each with its own fingerprint, under a lock, published by a rename), the one that
`python -m experiments.kitti` reads: another split reuses the sequences built and builds the rest.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import fcntl
import hashlib
import json
import os
import shutil
import sys
from typing import Any, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from bevodom_jax import config as config_lib
from bevodom_jax.data import example_spec as spec
from bevodom_jax.data import input_pipeline
from data_prep import fake_kitti
from data_prep import kitti_layout
from data_prep import tfrecord_writer

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


class BuildError(ValueError):
  """Bad input or output folder for a dataset build (reported without a traceback by the CLI)."""


def sequence_ids(names: list[str]) -> dict[str, int]:
  """KITTI numbers as ids when every name is a number ("09" -> 9), else positions in sorted order."""
  if all(n.isdigit() for n in names):
    ids = {n: int(n) for n in names}
    if len(set(ids.values())) == len(ids):
      return ids
  return {n: k for k, n in enumerate(sorted(names))}


def read_png(path: str, image_size: tuple[int, int]) -> bytes:
  """The file's bytes after checking it is an 8-bit PNG of `image_size` (W, H) that decodes."""
  try:
    with open(path, "rb") as f:
      data = f.read()
  except OSError as e:
    raise BuildError(f"{path}: cannot read ({e.strerror})") from None
  if not data.startswith(PNG_SIGNATURE):
    raise BuildError(f"{path}: not a PNG file (expected the PNG signature)")
  if not data.endswith(PNG_IEND):  # libpng decodes a cut-off file with only a warning
    raise BuildError(f"{path}: truncated PNG ({len(data)} bytes, no IEND chunk at the end)")
  img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
  if img is None:
    raise BuildError(f"{path}: PNG does not decode (corrupt or truncated)")
  if img.dtype != np.uint8:
    raise BuildError(f"{path}: {img.dtype} pixels, expected 8-bit")
  w, h = image_size
  if img.shape[:2] != (h, w):
    raise BuildError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, the sequence's first "
                     f"image is {w}x{h} (W x H)")
  return data


def load_sequences(kitti_root: str, names: Sequence[str] | None) -> list[Any]:
  if not os.path.isdir(kitti_root):
    raise BuildError(f"--kitti-root {kitti_root!r} is not a folder")
  explicit = names is not None
  names = list(names) if explicit else list(kitti_layout.list_sequences(kitti_root))
  if not names:
    raise BuildError(f"{kitti_root}: no sequences found (expected sequences/XX/image_2)")
  if len(set(names)) != len(names):
    raise BuildError(f"--sequences lists a sequence twice: {names}")
  seqs = []
  for name in names:
    try:
      spec.check_split_name(name)
    except ValueError as e:
      raise BuildError(str(e)) from None
    # Images are decoded and checked while the shards are written (`read_png`), not twice.
    seq = kitti_layout.load_sequence(kitti_root, name, require_poses=explicit, check_images=False)
    if seq.cam0_poses is None:  # KITTI 11-21: no ground truth, useless for training/evaluation
      print(f"note: sequence {name} has no poses file; skipped", file=sys.stderr)
      continue
    n = len(seq.image_paths)
    if not (len(seq.times) == n == len(seq.cam0_poses)):
      raise BuildError(f"sequence {name}: {n} images, {len(seq.times)} timestamps, "
                       f"{len(seq.cam0_poses)} poses (expected equal counts)")
    seqs.append(seq)
  if not seqs:
    raise BuildError(f"{kitti_root}: none of the sequences {names} has poses")
  return seqs


def _shard_fingerprint(plan: tfrecord_writer.ShardPlan, seq: Any, seq_id: int, ego: np.ndarray,
                       ego3: np.ndarray) -> str:
  """Hash of everything a shard is made from (cheap: file sizes and mtimes, not image bytes)."""
  lo, hi = plan.first_frame, plan.first_frame + plan.num_frames
  h = hashlib.sha256()
  h.update(json.dumps({"spec": spec.SPEC_VERSION, "plan": [plan.split, plan.index, plan.count,
                       lo, hi], "id": seq_id, "size": list(seq.image_size)}).encode())
  for a in (seq.K, seq.cam_to_ego, ego[lo:hi], ego3[lo:hi], np.asarray(seq.times)[lo:hi]):
    h.update(np.ascontiguousarray(a, np.float64).tobytes())
  for path in seq.image_paths[lo:hi]:
    st = os.stat(path)
    h.update(f"{os.path.basename(path)}:{st.st_size}:{st.st_mtime_ns}".encode())
  return h.hexdigest()


def _frame_examples(seq: Any, seq_id: int, ego: np.ndarray, ego3: np.ndarray, lo: int, hi: int,
                    pool: concurrent.futures.Executor, progress: Any):
  """Serialized frames lo..hi-1 of `seq`, in order (PNG reads + checks run on `pool`)."""
  K = np.asarray(seq.K, np.float32)
  cam_to_ego = np.asarray(seq.cam_to_ego, np.float32)
  w, h = seq.image_size
  pngs = pool.map(lambda p: read_png(p, (w, h)), seq.image_paths[lo:hi])
  for i, png in zip(range(lo, hi), pngs):
    yield tfrecord_writer.serialize_frame({
        "image/png": png, "image/height": h, "image/width": w, "camera/K": K,
        "camera/cam_to_ego": cam_to_ego, "pose/ego": ego[i], "pose/ego_3dof": ego3[i],
        "sequence/name": seq.name, "sequence/id": seq_id, "frame/index": i,
        "frame/timestamp": float(seq.times[i])})
    progress.update(1)


@dataclasses.dataclass(frozen=True)
class _Inputs:
  """What a build of `seqs` is made from, and the fingerprints it is checked against."""

  seqs: list[Any]
  ids: dict[str, int]
  poses: dict[str, tuple[np.ndarray, np.ndarray]]
  plans: list[tfrecord_writer.ShardPlan]
  fingerprints: list[str]
  build_fp: str


def _inputs(kitti_root: str, sequences: Sequence[str] | None, frames_per_shard: int,
            ids: dict[str, int] | None = None) -> _Inputs:
  seqs = load_sequences(kitti_root, sequences)
  ids = ids or sequence_ids([s.name for s in seqs])
  poses = {s.name: (np.asarray(s.ego_poses(), np.float64), np.asarray(s.ego_poses_3dof(),
                                                                      np.float64)) for s in seqs}
  for s in seqs:
    n = len(s.image_paths)
    if poses[s.name][0].shape != (n, 4, 4) or poses[s.name][1].shape != (n, 3):
      raise BuildError(f"sequence {s.name}: ego poses {poses[s.name][0].shape} / "
                       f"{poses[s.name][1].shape}, expected ({n}, 4, 4) / ({n}, 3)")
  plans = tfrecord_writer.plan_shards([(s.name, len(s.image_paths)) for s in seqs],
                                      frames_per_shard)
  by_name = {s.name: s for s in seqs}
  fingerprints = [_shard_fingerprint(p, by_name[p.sequence], ids[p.sequence],
                                     *poses[p.sequence]) for p in plans]
  build_fp = hashlib.sha256("".join(fingerprints).encode()).hexdigest()
  return _Inputs(seqs, ids, poses, plans, fingerprints, build_fp)


def build_dataset(kitti_root: str, out_dir: str, sequences: Sequence[str] | None = None, *,
                  frames_per_shard: int = 256, workers: int = 2, overwrite: bool = False,
                  progress: bool = True, ids: dict[str, int] | None = None) -> dict[str, Any]:
  """Builds (or resumes, or confirms) the TFRecord dataset of `sequences`; returns the manifest.

  `sequences=None`: every sequence under `kitti_root` that has a poses file. A complete dataset of
  the same inputs in `out_dir` is left as is; a different one is an error unless `overwrite`.
  `ids`: sequence name -> id (default `sequence_ids` of the sequences built).
  """
  kitti_root = os.path.abspath(kitti_root)
  inp = _inputs(kitti_root, sequences, frames_per_shard, ids)
  seqs, ids, poses, plans, fingerprints, build_fp = (
      inp.seqs, inp.ids, inp.poses, inp.plans, inp.fingerprints, inp.build_fp)
  by_name = {s.name: s for s in seqs}

  os.makedirs(out_dir, exist_ok=True)
  manifest_path = os.path.join(out_dir, spec.MANIFEST_NAME)
  if os.path.exists(manifest_path):
    try:
      with open(manifest_path) as f:
        old = json.load(f)
    except (OSError, json.JSONDecodeError):
      old = {}
    if old.get("build_fingerprint") == build_fp and old.get("spec_version") == spec.SPEC_VERSION:
      print(f"{out_dir}: dataset is complete and up to date", file=sys.stderr)
      return old
    if not overwrite:
      raise BuildError(f"{out_dir} already holds a different dataset ({manifest_path}); pass "
                       f"--overwrite to replace it or choose another --out")
    os.remove(manifest_path)  # from here on the folder does not read as complete
  tfrecord_writer.remove_stale(out_dir, plans)

  records = []
  total = sum(p.num_frames for p in plans)
  with tqdm(total=total, unit="frame", desc="tfrecords", disable=not progress) as bar, \
      concurrent.futures.ThreadPoolExecutor(max(1, workers)) as pool:
    for plan, fp in zip(plans, fingerprints):
      rec = tfrecord_writer.finished_shard(out_dir, plan, fp)
      if rec is None:
        seq = by_name[plan.sequence]
        frames = _frame_examples(seq, ids[seq.name], *poses[seq.name], plan.first_frame,
                                 plan.first_frame + plan.num_frames, pool, bar)
        rec = tfrecord_writer.write_shard(out_dir, plan, fp, frames)
      else:
        bar.update(plan.num_frames)
      records.append(rec)

  manifest = {
      "source_root": kitti_root,
      "build_fingerprint": build_fp,
      "frames_per_shard": frames_per_shard,
      "num_frames": total,
      "image_size": (list(seqs[0].image_size)
                     if len({tuple(s.image_size) for s in seqs}) == 1 else None),
      "shards": records,
      "sequences": [{
          "name": s.name, "id": ids[s.name], "num_frames": len(s.image_paths),
          "image_size": list(s.image_size),
          "shards": [r["file"] for r in records if r["sequence"] == s.name],
          "P2": np.asarray(s.P2, np.float64).reshape(-1).tolist(),
          "K": np.asarray(s.K, np.float64).reshape(-1).tolist(),
          "cam2_offset": np.asarray(s.cam2_offset, np.float64).reshape(-1).tolist(),
          "cam_to_ego": np.asarray(s.cam_to_ego, np.float64).reshape(-1).tolist(),
          "source_dir": os.path.dirname(os.path.abspath(s.image_paths[0])),
          "times": np.asarray(s.times, np.float64).tolist(),
          "ego_poses": poses[s.name][0].reshape(-1, 16).tolist(),
          "ego_poses_3dof": poses[s.name][1].tolist(),
      } for s in seqs],
  }
  return tfrecord_writer.write_manifest(out_dir, manifest)


# ---------------------------------------------------------------------------------------------
# Per-sequence cache: one dataset folder per sequence, shared by every split.

CACHE_ENV = "BEVODOM_CACHE"
DEFAULT_CACHE = os.path.join("runs", "cache")


def default_cache_dir() -> str:
  """`$BEVODOM_CACHE` if set, else `runs/cache` (under the current folder), absolute."""
  return os.path.abspath(os.environ.get(CACHE_ENV) or DEFAULT_CACHE)


def dataset_cache_dir(kitti_root: str, cache_dir: str = "") -> str:
  """`<cache_dir>/tfrecords/<root name>-<hash of its real path>`: the cache folder of one root."""
  root = os.path.realpath(kitti_root)
  key = hashlib.sha256(root.encode()).hexdigest()[:10]
  return os.path.join(os.path.abspath(cache_dir or default_cache_dir()), "tfrecords",
                      f"{os.path.basename(root) or 'root'}-{key}")


def cache_sequence_id(name: str) -> int:
  """The id of a sequence in a cache, a function of its name alone (so that every split gets the
  same one): int(name) for a number ("09" -> 9, as `sequence_ids`), else a 31-bit name hash."""
  if name.isdigit() and int(name) < 2**31:
    return int(name)
  return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little") & 0x7FFFFFFF


def _published_fingerprint(seq_dir: str) -> str:
  try:
    with open(os.path.join(seq_dir, spec.MANIFEST_NAME)) as f:
      old = json.load(f)
  except (OSError, json.JSONDecodeError):
    return ""
  return old.get("build_fingerprint", "") if old.get("spec_version") == spec.SPEC_VERSION else ""


def _fsync_dir(path: str) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


def _publish(partial: str, final: str) -> None:
  """Moves the finished folder `partial` to `final` by renames (a reader sees the old or the new
  folder, or, during a rebuild's swap, none), then deletes the old one."""
  parent = os.path.dirname(final)
  old = None
  if os.path.exists(final):
    old = os.path.join(parent, f".{os.path.basename(final)}.old-{os.getpid()}")
    os.rename(final, old)
  os.rename(partial, final)
  _fsync_dir(parent)
  if old is not None:
    shutil.rmtree(old)


def build_cache(kitti_root: str, cache_dir: str, sequences: Sequence[str] | None = None, *,
                frames_per_shard: int = 256, workers: int = 2, overwrite: bool = False,
                progress: bool = True) -> dict[str, str]:
  """Builds the missing or out-of-date sequences of the per-sequence cache `cache_dir`.

  Each sequence is a dataset folder `<cache_dir>/<seq>/` of its own (shards + manifest with the
  fingerprint of its sources). Under the lock `<cache_dir>/<seq>.lock` (fcntl.flock; a second
  build of the same sequence waits, then finds it built) a sequence is reused when its recorded
  fingerprint equals the sources', else built (or resumed) in `<cache_dir>/.<seq>.partial/` and
  published by a directory rename. `overwrite`: rebuild the sequences even when up to date.
  `sequences=None`: every sequence with a poses file. Returns name -> "reused" | "built" |
  "rebuilt". Read it with `example_spec.read_manifest(cache_dir)`.
  """
  kitti_root = os.path.abspath(kitti_root)
  names = (list(sequences) if sequences is not None
           else [s.name for s in load_sequences(kitti_root, None)])
  if len(set(names)) != len(names):
    raise BuildError(f"sequences lists a sequence twice: {names}")
  for name in names:
    if name.startswith("."):
      raise BuildError(f"sequence name {name!r}: a cache sequence name must not start with '.'")
  try:
    os.makedirs(cache_dir, exist_ok=True)
  except OSError as e:
    raise BuildError(f"cache folder {cache_dir}: cannot create ({e.strerror}); set "
                     f"${CACHE_ENV} or pass --cache-dir") from None
  status = {}
  for name in names:
    ids = {name: cache_sequence_id(name)}
    final = os.path.join(cache_dir, name)
    with open(os.path.join(cache_dir, name + ".lock"), "a+") as lock:
      try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except BlockingIOError:
        print(f"sequence {name}: another process is building it in {cache_dir}; waiting",
              file=sys.stderr)
        fcntl.flock(lock, fcntl.LOCK_EX)
      build_fp = _inputs(kitti_root, [name], frames_per_shard, ids).build_fp
      old_fp = _published_fingerprint(final)
      if old_fp == build_fp and not overwrite:
        status[name] = "reused"
        continue
      if overwrite and old_fp:
        print(f"sequence {name}: rebuilding in {final} (forced: --overwrite)", file=sys.stderr)
      elif os.path.exists(final):
        print(f"sequence {name}: source changed (fingerprint {old_fp[:12] or 'unreadable'} -> "
              f"{build_fp[:12]}); rebuilding {final}", file=sys.stderr)
      else:
        print(f"sequence {name}: building {final}", file=sys.stderr)
      partial = os.path.join(cache_dir, f".{name}.partial")
      build_dataset(kitti_root, partial, [name], frames_per_shard=frames_per_shard,
                    workers=workers, overwrite=True, progress=progress, ids=ids)
      status[name] = "rebuilt" if os.path.exists(final) else "built"
      _publish(partial, final)
  return status


# ---------------------------------------------------------------------------------------------
# CLI.


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(
      prog="python -m data_prep.kitti", description=__doc__,
      formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--kitti-root", help="KITTI odometry root (holds sequences/ and poses/)")
  p.add_argument("--out", default="", help="output folder of a single-folder TFRecord dataset")
  p.add_argument("--cache-dir", default="",
                 help="instead of --out: build the per-sequence cache of --kitti-root under this "
                      "folder (<cache-dir>/tfrecords/<root>-<hash>/<seq>/; what "
                      "`python -m experiments.kitti` uses)")
  p.add_argument("--sequences", help="comma-separated sequence names (default: every sequence "
                 "with a poses file)")
  p.add_argument("--frames-per-shard", type=int, default=256,
                 help="frames per shard (default 256; ~200 MB at KITTI size)")
  p.add_argument("--workers", type=int, default=2, help="threads reading/checking PNGs")
  p.add_argument("--overwrite", action="store_true",
                 help="replace a different complete dataset in --out; with --cache-dir: "
                      "rebuild the sequences even when up to date")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  b = p.add_argument_group("benchmark (tf.data throughput; not a test)")
  b.add_argument("--benchmark", action="store_true",
                 help="time the training input pipeline on the dataset in --out (built first "
                 "from --kitti-root if given, else from a fake KITTI-size layout)")
  b.add_argument("--image-hw", default="384,1216", help="network input H,W (default the paper's)")
  b.add_argument("--batch", type=int, default=16, help="global batch (pairs)")
  b.add_argument("--batches", type=int, default=20, help="timed batches")
  b.add_argument("--parallel-calls", type=int, default=2, help="data.num_parallel_calls")
  b.add_argument("--shuffle-buffer", type=int, default=512, help="data.shuffle_buffer (frames)")
  b.add_argument("--uint8", action="store_true",
                 help="time batches with uint8 images (normalize=False: normalised on device)")
  return p.parse_args(argv)


def _benchmark(args: argparse.Namespace) -> None:
  if not args.out:
    raise BuildError("--benchmark needs --out DIR")
  manifest = os.path.join(args.out, spec.MANIFEST_NAME)
  if not os.path.exists(manifest):
    root = args.kitti_root
    if root is None:
      root = os.path.join(args.out, "fake_kitti")
      print(f"writing a fake KITTI-size layout (1241x376) to {root}", file=sys.stderr)
      fake_kitti.write_fake_layout(root, {"00": 160, "01": 160}, image_size=(1241, 376))
    build_dataset(root, args.out, args.sequences.split(",") if args.sequences else None,
                  frames_per_shard=args.frames_per_shard, workers=args.workers,
                  progress=not args.no_progress)
  info = spec.read_manifest(args.out)
  h, w = (int(v) for v in args.image_hw.split(","))
  data_cfg = dataclasses.replace(
      config_lib.DataConfig(), image_hw=(h, w), train_sequences=tuple(sorted(info.sequences)),
      num_parallel_calls=args.parallel_calls, shuffle_buffer=args.shuffle_buffer)
  result = input_pipeline.benchmark_pipeline(args.out, data_cfg, global_batch=args.batch,
                                             num_batches=args.batches, normalize=not args.uint8)
  print(json.dumps(result, indent=1))


def main(argv: Sequence[str] | None = None) -> int:
  args = _parse_args(argv)
  try:
    if args.benchmark:
      _benchmark(args)
      return 0
    if not args.kitti_root:
      raise BuildError("--kitti-root is required (except with --benchmark)")
    if bool(args.out) == bool(args.cache_dir):
      raise BuildError("pass exactly one of --out DIR (one folder) and --cache-dir DIR "
                       "(per-sequence cache)")
    seqs = [s.strip() for s in args.sequences.split(",") if s.strip()] if args.sequences else None
    if args.cache_dir:
      out = dataset_cache_dir(args.kitti_root, args.cache_dir)
      status = build_cache(args.kitti_root, out, seqs, frames_per_shard=args.frames_per_shard,
                           workers=args.workers, overwrite=args.overwrite,
                           progress=not args.no_progress)
      print(f"{out}: " + ", ".join(f"{k} {v}" for k, v in status.items()))
      return 0
    manifest = build_dataset(args.kitti_root, args.out, seqs,
                             frames_per_shard=args.frames_per_shard, workers=args.workers,
                             overwrite=args.overwrite, progress=not args.no_progress)
  except (BuildError, kitti_layout.KittiFormatError, spec.DatasetError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print("interrupted: the dataset is incomplete (no manifest); rerun the same command to "
          "resume", file=sys.stderr)
    return 130
  n = sum(s["num_frames"] for s in manifest["sequences"])
  print(f"{args.out}: {n} frames of {len(manifest['sequences'])} sequence(s) in "
        f"{len(manifest['shards'])} shards; content hash {manifest['content_hash'][:16]}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
