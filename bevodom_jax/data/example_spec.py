"""What one serialized frame holds, how shards are named, and the dataset manifest.

Shared by the writer (`data_prep.tfrecord_writer`, `data_prep.kitti`) and the reader
(`bevodom_jax.data.input_pipeline`). Pure Python + NumPy: importing this module never imports
TensorFlow.

A dataset folder holds, per split (one split per sequence, named by the sequence):
  `<split>-00000-of-000NN.tfrecord`  frames of that sequence, contiguous and in order;
  `<shard>.done.json`               written right after the shard is renamed into place (resume);
  `manifest.json`                   written LAST: its presence is what makes the folder a dataset.
Each frame is stored once, as a `tf.train.Example` with the features in `FEATURES`; pairs are
formed by the input pipeline, not on disk.

A per-sequence cache folder (`data_prep.kitti.build_cache`) holds one such dataset folder per
sequence, `<cache>/<seq>/` (its own manifest and source fingerprint, published by a directory
rename), plus `<seq>.lock` files and `.<seq>.partial/` builds in progress. `read_manifest` reads
either kind: a cache folder reads as the union of its published sequences.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from typing import Any

import numpy as np

SPEC_VERSION = 1
FORMAT = "bevodom_jax.frames"
MANIFEST_NAME = "manifest.json"
DONE_SUFFIX = ".done.json"
TMP_SUFFIX = ".tmp"
_SPLIT_RE = re.compile(r"^[A-Za-z0-9_.]+$")
SHARD_RE = re.compile(r"^(?P<split>[A-Za-z0-9_.]+)-(?P<index>\d{5})-of-(?P<count>\d{5})\.tfrecord$")


@dataclasses.dataclass(frozen=True)
class Feature:
  """One feature of a serialized frame.

  `dtype`: "bytes" (one byte string), "int64" / "float32" (tf.train Int64List / FloatList with
  `prod(shape)` values, row-major), "float64" (raw little-endian float64 bytes of `prod(shape)`
  values, because tf.train has no double list and poses need the precision over kilometres).
  """

  name: str
  dtype: str
  shape: tuple[int, ...]
  doc: str

  @property
  def size(self) -> int:
    return int(np.prod(self.shape, dtype=np.int64)) if self.shape else 1


FEATURES: tuple[Feature, ...] = (
    Feature("image/png", "bytes", (), "the source PNG file's bytes, unchanged (validated decodable)"),
    Feature("image/height", "int64", (), "native image height H0"),
    Feature("image/width", "int64", (), "native image width W0"),
    Feature("camera/K", "float32", (3, 3), "intrinsics at native resolution, from the sequence's P2"),
    Feature("camera/cam_to_ego", "float32", (4, 4), "maps camera points into the ego frame"),
    Feature("pose/ego", "float64", (4, 4), "E_i: ego pose in the world (6-DoF)"),
    Feature("pose/ego_3dof", "float64", (3,), "E_i projected to the plane: x, y (m), yaw (rad)"),
    Feature("sequence/name", "bytes", (), "sequence name, e.g. b'09'"),
    Feature("sequence/id", "int64", (), "integer id of the sequence (manifest `sequences[].id`)"),
    Feature("frame/index", "int64", (), "frame index within its sequence (0-based)"),
    Feature("frame/timestamp", "float64", (), "seconds (KITTI times.txt)"),
)
FEATURES_BY_NAME = {f.name: f for f in FEATURES}

_NP_DTYPES = {"int64": np.int64, "float32": np.float32, "float64": np.float64}


def check_split_name(split: str) -> str:
  if not _SPLIT_RE.match(split):
    raise ValueError(f"split/sequence name {split!r}: expected letters, digits, '_' or '.' only")
  return split


def shard_name(split: str, index: int, count: int) -> str:
  """`<split>-00003-of-00018.tfrecord`."""
  check_split_name(split)
  if not 0 <= index < count <= 99999:
    raise ValueError(f"shard index {index} of {count}: expected 0 <= index < count <= 99999")
  return f"{split}-{index:05d}-of-{count:05d}.tfrecord"


def frame_values(values: dict[str, Any]) -> dict[str, Any]:
  """Checks one frame's values (keyed by feature name) against `FEATURES`.

  Returns bytes for "bytes" features and flat NumPy arrays of the spec dtype otherwise.
  """
  out = {}
  missing = set(FEATURES_BY_NAME) - set(values)
  unknown = set(values) - set(FEATURES_BY_NAME)
  if missing or unknown:
    raise ValueError(f"frame features: missing {sorted(missing)}, unknown {sorted(unknown)}")
  for f in FEATURES:
    v = values[f.name]
    if f.dtype == "bytes":
      if isinstance(v, str):
        v = v.encode()
      if not isinstance(v, bytes):
        raise ValueError(f"feature {f.name}: expected bytes, got {type(v).__name__}")
      out[f.name] = v
      continue
    arr = np.asarray(v, dtype=_NP_DTYPES[f.dtype])
    if arr.shape != f.shape:
      raise ValueError(f"feature {f.name}: expected shape {f.shape}, got {arr.shape}")
    if f.dtype != "int64" and not np.all(np.isfinite(arr)):
      raise ValueError(f"feature {f.name}: non-finite values {arr.ravel().tolist()}")
    out[f.name] = arr.reshape(-1)
  return out


def float64_bytes(values: np.ndarray) -> bytes:
  return np.asarray(values, dtype="<f8").reshape(-1).tobytes()


# ---------------------------------------------------------------------------------------------
# Manifest.


class DatasetError(ValueError):
  """A dataset folder that is missing, incomplete or inconsistent."""


def content_hash(manifest: dict[str, Any]) -> str:
  """sha256 over what the data is (spec, per-shard hashes, per-sequence metadata and poses).

  Independent of where it was built from (`source_root`) so the same data hashes the same.
  """
  h = hashlib.sha256()
  h.update(json.dumps({"spec_version": manifest["spec_version"], "format": manifest["format"]},
                      sort_keys=True).encode())
  for shard in manifest["shards"]:
    h.update(json.dumps({k: shard[k] for k in ("file", "sequence", "first_frame", "num_frames",
                                               "num_bytes", "sha256")}, sort_keys=True).encode())
  for seq in manifest["sequences"]:
    h.update(json.dumps({k: v for k, v in seq.items() if k != "source_dir"},
                        sort_keys=True).encode())
  return h.hexdigest()


@dataclasses.dataclass(frozen=True)
class ShardInfo:
  file: str  # absolute path
  sequence: str
  first_frame: int
  num_frames: int


@dataclasses.dataclass(frozen=True)
class SequenceInfo:
  """One sequence of a dataset (all arrays float64, native resolution).

  `image_size` (W0, H0); `K f64[3,3]`; `cam_to_ego f64[4,4]`; `times f64[N]`;
  `ego_poses f64[N,4,4]` (E_i); `ego_poses_3dof f64[N,3]` (x, y, yaw); `shards` in frame order.
  """

  name: str
  id: int
  num_frames: int
  image_size: tuple[int, int]
  K: np.ndarray
  cam_to_ego: np.ndarray
  times: np.ndarray
  ego_poses: np.ndarray
  ego_poses_3dof: np.ndarray
  shards: tuple[ShardInfo, ...]


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
  root: str
  manifest: dict[str, Any]
  sequences: dict[str, SequenceInfo]

  @property
  def content_hash(self) -> str:
    return self.manifest["content_hash"]

  def sequence(self, name: str) -> SequenceInfo:
    if name not in self.sequences:
      where = (os.path.join(self.root, MANIFEST_NAME) if self.manifest.get("layout") != LAYOUT_CACHE
               else f"{self.root} (per-sequence cache)")
      raise DatasetError(f"{where}: no sequence {name!r}; the dataset holds "
                         f"{sorted(self.sequences)}")
    return self.sequences[name]


LAYOUT_CACHE = "per_sequence_cache"


def cached_sequences(root: str) -> list[str]:
  """Names of the published sequence folders (`<root>/<seq>/manifest.json`) of a cache folder."""
  if not os.path.isdir(root):
    return []
  return sorted(n for n in os.listdir(root) if not n.startswith(".") and os.path.isfile(
      os.path.join(root, n, MANIFEST_NAME)))


def read_manifest(root: str) -> DatasetInfo:
  """Reads and checks `<root>/manifest.json`, or the union of a per-sequence cache folder's
  `<root>/<seq>/manifest.json`; refuses folders with neither (incomplete builds)."""
  path = os.path.join(root, MANIFEST_NAME)
  if not os.path.isdir(root):
    raise DatasetError(f"TFRecord dataset folder {root!r} does not exist")
  if not os.path.exists(path):
    names = cached_sequences(root)
    if names:
      return _read_cache(root, names)
    raise DatasetError(
        f"{path} not found: {root!r} is not a complete TFRecord dataset (the manifest is written "
        f"last, so the build was not run or was interrupted) and holds no published sequence "
        f"folder (<seq>/{MANIFEST_NAME}). Build or resume it with "
        f"`python -m data_prep.kitti --kitti-root DIR --out {root}`.")
  return _read_folder(root)


def _read_cache(root: str, names: list[str]) -> DatasetInfo:
  """The union of the sequence folders `names` of a cache folder, as one `DatasetInfo`."""
  sequences: dict[str, SequenceInfo] = {}
  merged: dict[str, Any] = {"format": FORMAT, "spec_version": SPEC_VERSION,
                            "layout": LAYOUT_CACHE, "shards": [], "sequences": []}
  by_id: dict[int, str] = {}
  for name in names:
    part = _read_folder(os.path.join(root, name))
    if list(part.sequences) != [name]:
      raise DatasetError(f"{os.path.join(root, name, MANIFEST_NAME)}: holds sequences "
                         f"{sorted(part.sequences)}, expected only {name!r} (its folder name)")
    seq = part.sequences[name]
    if seq.id in by_id:
      raise DatasetError(f"{os.path.join(root, name, MANIFEST_NAME)}: sequence id {seq.id} is "
                         f"also the id of sequence {by_id[seq.id]!r} in {root}")
    by_id[seq.id] = name
    sequences[name] = seq
    merged["shards"] += [dict(s, file=f"{name}/{s['file']}") for s in part.manifest["shards"]]
    merged["sequences"] += part.manifest["sequences"]
  merged["content_hash"] = content_hash(merged)
  return DatasetInfo(root=os.path.abspath(root), manifest=merged, sequences=sequences)


def _read_folder(root: str) -> DatasetInfo:
  path = os.path.join(root, MANIFEST_NAME)
  try:
    with open(path) as f:
      manifest = json.load(f)
  except json.JSONDecodeError as e:
    raise DatasetError(f"{path}: not valid JSON ({e})") from None
  if manifest.get("format") != FORMAT or manifest.get("spec_version") != SPEC_VERSION:
    raise DatasetError(f"{path}: format {manifest.get('format')!r} spec_version "
                       f"{manifest.get('spec_version')!r}; this reader expects {FORMAT!r} "
                       f"version {SPEC_VERSION}. Rebuild the dataset.")
  if content_hash(manifest) != manifest.get("content_hash"):
    raise DatasetError(f"{path}: content_hash does not match the manifest's contents (edited?)")
  shards_by_seq: dict[str, list[ShardInfo]] = {}
  for shard in manifest["shards"]:
    file = os.path.join(root, shard["file"])
    if not os.path.exists(file):
      raise DatasetError(f"{path}: shard {shard['file']} is listed but missing")
    if os.path.getsize(file) != shard["num_bytes"]:
      raise DatasetError(f"{file}: {os.path.getsize(file)} bytes, the manifest records "
                         f"{shard['num_bytes']} (truncated or replaced)")
    shards_by_seq.setdefault(shard["sequence"], []).append(
        ShardInfo(file, shard["sequence"], int(shard["first_frame"]), int(shard["num_frames"])))
  sequences = {}
  for seq in manifest["sequences"]:
    name = seq["name"]
    shards = tuple(sorted(shards_by_seq.get(name, []), key=lambda s: s.first_frame))
    n = int(seq["num_frames"])
    covered = [s.first_frame for s in shards] == list(
        np.cumsum([0] + [s.num_frames for s in shards[:-1]])) and sum(
            s.num_frames for s in shards) == n
    if not covered:
      raise DatasetError(f"{path}: the shards of sequence {name!r} do not cover frames 0..{n - 1}")
    sequences[name] = SequenceInfo(
        name=name, id=int(seq["id"]), num_frames=n, image_size=tuple(seq["image_size"]),
        K=np.asarray(seq["K"], np.float64).reshape(3, 3),
        cam_to_ego=np.asarray(seq["cam_to_ego"], np.float64).reshape(4, 4),
        times=np.asarray(seq["times"], np.float64).reshape(n),
        ego_poses=np.asarray(seq["ego_poses"], np.float64).reshape(n, 4, 4),
        ego_poses_3dof=np.asarray(seq["ego_poses_3dof"], np.float64).reshape(n, 3),
        shards=shards)
  return DatasetInfo(root=os.path.abspath(root), manifest=manifest, sequences=sequences)
