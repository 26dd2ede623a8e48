"""TFRecord shards of serialized frames + `manifest.json`, written atomically and resumably.

A shard is written to `<file>.tmp` and renamed into place, then `<file>.done.json` records its
plan, frame count, size, sha256 and a fingerprint of its sources; a rerun skips a shard only when
that record matches the new plan and the file size. The manifest is written last (temp + rename),
so a folder without it is an unfinished build and the reader refuses it. Feature layout and
naming: `bevodom_jax.data.example_spec`. TensorFlow is imported lazily (serialization only).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Iterable

from bevodom_jax import io_utils
from bevodom_jax.data import example_spec as spec
from bevodom_jax.data.input_pipeline import import_tf


@dataclasses.dataclass(frozen=True)
class ShardPlan:
  """Frames [first_frame, first_frame + num_frames) of `sequence`, as shard `index` of `count`."""

  split: str
  index: int
  count: int
  sequence: str
  first_frame: int
  num_frames: int

  @property
  def file(self) -> str:
    return spec.shard_name(self.split, self.index, self.count)


def plan_shards(sequences: list[tuple[str, int]], frames_per_shard: int) -> list[ShardPlan]:
  """One split per sequence, `ceil(n / frames_per_shard)` shards of near-equal size each."""
  if frames_per_shard < 1:
    raise ValueError(f"frames_per_shard must be >= 1, got {frames_per_shard}")
  plans = []
  for name, n in sequences:
    if n < 1:
      raise ValueError(f"sequence {name!r} has no frames")
    count = -(-n // frames_per_shard)
    bounds = [round(k * n / count) for k in range(count + 1)]
    plans += [ShardPlan(name, k, count, name, bounds[k], bounds[k + 1] - bounds[k])
              for k in range(count)]
  return plans


def serialize_frame(values: dict[str, Any]) -> bytes:
  """`tf.train.Example` bytes of one frame; `values` keyed by `spec.FEATURES` names."""
  tf = import_tf()
  checked = spec.frame_values(values)
  feature = {}
  for f in spec.FEATURES:
    v = checked[f.name]
    if f.dtype == "bytes":
      feature[f.name] = tf.train.Feature(bytes_list=tf.train.BytesList(value=[v]))
    elif f.dtype == "int64":
      feature[f.name] = tf.train.Feature(int64_list=tf.train.Int64List(value=v.tolist()))
    elif f.dtype == "float32":
      feature[f.name] = tf.train.Feature(float_list=tf.train.FloatList(value=v.tolist()))
    else:  # float64 as raw little-endian bytes
      feature[f.name] = tf.train.Feature(
          bytes_list=tf.train.BytesList(value=[spec.float64_bytes(v)]))
  example = tf.train.Example(features=tf.train.Features(feature=feature))
  # deterministic: map entries in key order, so every process writes the same bytes (the
  # default order varies between processes, and so would the shard sha256s of two builds).
  return example.SerializeToString(deterministic=True)


def write_json_atomic(path: str, obj: Any) -> None:
  """`obj` as JSON via `<path>.tmp` (which `remove_stale` recognises), fsync, rename."""
  io_utils.write_atomic(path, json.dumps(obj, indent=1), tmp_path=path + spec.TMP_SUFFIX,
                        fsync=True)


def _record(plan: ShardPlan, num_bytes: int, sha256: str, fingerprint: str) -> dict[str, Any]:
  return {"file": plan.file, "split": plan.split, "sequence": plan.sequence,
          "first_frame": plan.first_frame, "num_frames": plan.num_frames,
          "num_bytes": num_bytes, "sha256": sha256, "fingerprint": fingerprint,
          "spec_version": spec.SPEC_VERSION}


def finished_shard(out_dir: str, plan: ShardPlan, fingerprint: str) -> dict[str, Any] | None:
  """The shard's record if it was completely written for this plan and these sources, else None."""
  path = os.path.join(out_dir, plan.file)
  done = path + spec.DONE_SUFFIX
  if not (os.path.exists(path) and os.path.exists(done)):
    return None
  try:
    with open(done) as f:
      rec = json.load(f)
  except (OSError, json.JSONDecodeError):
    return None
  expect = _record(plan, os.path.getsize(path), rec.get("sha256", ""), fingerprint)
  return rec if rec == expect else None


def write_shard(out_dir: str, plan: ShardPlan, fingerprint: str,
                examples: Iterable[bytes]) -> dict[str, Any]:
  """Writes `examples` (exactly `plan.num_frames` serialized frames) as one shard; returns its record."""
  tf = import_tf()
  path = os.path.join(out_dir, plan.file)
  for stale in (path + spec.DONE_SUFFIX, path):  # never leave an old record next to a new file
    if os.path.exists(stale):
      os.remove(stale)
  count = 0
  with io_utils.atomic_path(path, tmp_path=path + spec.TMP_SUFFIX, fsync=True) as tmp:
    with tf.io.TFRecordWriter(tmp) as writer:
      for example in examples:
        writer.write(example)
        count += 1
    if count != plan.num_frames:
      raise ValueError(f"{plan.file}: got {count} frames, planned {plan.num_frames}")
    sha = io_utils.sha256_file(tmp)
  rec = _record(plan, os.path.getsize(path), sha, fingerprint)
  write_json_atomic(path + spec.DONE_SUFFIX, rec)
  return rec


def _is_ours(name: str) -> bool:
  """Shard, shard record or manifest file names this writer produces."""
  if name.endswith(spec.DONE_SUFFIX):
    name = name[:-len(spec.DONE_SUFFIX)]
  return bool(spec.SHARD_RE.match(name)) or name == spec.MANIFEST_NAME


def remove_stale(out_dir: str, plans: list[ShardPlan]) -> list[str]:
  """Removes our temp files and the shards (+ records) that are not in `plans`."""
  keep = {p.file for p in plans}
  removed = []
  for name in sorted(os.listdir(out_dir)):
    if name.endswith(spec.TMP_SUFFIX):
      stale = _is_ours(name[:-len(spec.TMP_SUFFIX)])
    else:
      base = name[:-len(spec.DONE_SUFFIX)] if name.endswith(spec.DONE_SUFFIX) else name
      stale = bool(spec.SHARD_RE.match(base)) and base not in keep
    if stale:
      os.remove(os.path.join(out_dir, name))
      removed.append(name)
  return removed


def write_manifest(out_dir: str, manifest: dict[str, Any]) -> dict[str, Any]:
  """Adds `content_hash` and writes `manifest.json` atomically (the build's last step)."""
  manifest = dict(manifest, format=spec.FORMAT, spec_version=spec.SPEC_VERSION)
  manifest["content_hash"] = spec.content_hash(manifest)
  write_json_atomic(os.path.join(out_dir, spec.MANIFEST_NAME), manifest)
  return manifest
