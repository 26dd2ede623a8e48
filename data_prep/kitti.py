"""Builds the TFRecord frame dataset from a KITTI-odometry-layout folder.

  python -m data_prep.kitti --kitti-root /data/kitti --out /data/kitti-tfrecords
  python -m data_prep.kitti --kitti-root /data/kitti --out DIR --sequences 00,01,09,10
  python -m data_prep.kitti --benchmark --out DIR      # tf.data examples/s at data.image_hw

Input layout (read by `data_prep.kitti_layout`): `<root>/sequences/XX/{image_2/*.png, calib.txt,
times.txt}` and `<root>/poses/XX.txt`. Output: one split per sequence,
`<seq>-00000-of-000NN.tfrecord` shards (frames contiguous and in order, each frame stored once) +
`manifest.json` (written last). The build is resumable: rerun the same command after an
interruption and finished shards are kept (checked against their recorded plan, size and source
fingerprint). Layout of a record: `bevodom_jax.data.example_spec`.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import hashlib
import json
import os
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


def build_dataset(kitti_root: str, out_dir: str, sequences: Sequence[str] | None = None, *,
                  frames_per_shard: int = 256, workers: int = 2, overwrite: bool = False,
                  progress: bool = True) -> dict[str, Any]:
  """Builds (or resumes, or confirms) the TFRecord dataset of `sequences`; returns the manifest.

  `sequences=None`: every sequence under `kitti_root` that has a poses file. A complete dataset of
  the same inputs in `out_dir` is left as is; a different one is an error unless `overwrite`.
  """
  kitti_root = os.path.abspath(kitti_root)
  seqs = load_sequences(kitti_root, sequences)
  ids = sequence_ids([s.name for s in seqs])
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
# CLI.


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(
      prog="python -m data_prep.kitti", description=__doc__,
      formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--kitti-root", help="KITTI odometry root (holds sequences/ and poses/)")
  p.add_argument("--out", required=True, help="output folder of the TFRecord dataset")
  p.add_argument("--sequences", help="comma-separated sequence names (default: every sequence "
                 "with a poses file)")
  p.add_argument("--frames-per-shard", type=int, default=256,
                 help="frames per shard (default 256; ~200 MB at KITTI size)")
  p.add_argument("--workers", type=int, default=2, help="threads reading/checking PNGs")
  p.add_argument("--overwrite", action="store_true",
                 help="replace a different complete dataset in --out")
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
    seqs = [s.strip() for s in args.sequences.split(",") if s.strip()] if args.sequences else None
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
