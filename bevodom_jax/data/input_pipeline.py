"""tf.data input pipeline: TFRecord frames -> training pairs / ordered evaluation pairs.

TensorFlow is imported lazily (inside functions, through `import_tf`), never sees a GPU and runs
on a few threads, so that it does not compete with JAX. Batches are dicts of NumPy arrays (the
batch contract in DESIGN.md): `images f32[B, 2, H, W, 3]` (RGB, ImageNet mean/std), `K f32[B, 3, 3]`
(at `image_hw`), `cam_to_ego f32[B, 4, 4]`, `rel_3dof f32[B, 3]` (x, y, yaw of T_{t+1<-t} from the
planar poses), `rel_6dof f32[B, 4, 4]` (inv(E_j) @ E_i), `seq_id i32[B]`, `frame_ids i32[B, 2]`,
`mask bool[B]`.

Training stream (one host; all ordering is planned on the host in NumPy, so it is exact and
cheap to resume):
- The host's shards: the shards of `data.train_sequences`, every `process_count`-th from
  `process_index` (file-level split).
- Pair candidates per shard (once): for frame i, every other frame j of the same shard with planar
  distance in [pair_min_dist_m, pair_max_dist_m] ("near"), and the subset whose |yaw change| lies
  in [rotation_min_deg, rotation_max_deg] ("rot"). Per epoch, frame i takes a partner from "rot"
  with probability `rotation_prob` when "rot" is non-empty, else from "near" (the authors' rule);
  frames without any candidate are not used. With `rotation_repeat` R > 0, frames whose "rot" is
  non-empty draw R more partners by the same rule (turn oversampling). Draws are counter-based
  hashes of (seed, epoch, sequence id, frame index): deterministic and independent of the host
  split.
- Epoch e: the shards in a seeded order, cut into groups of `G = max(1, shuffle_buffer //
  max shard frames)` shards. A group's frames are decoded and resized once (parallel,
  deterministic order) into one uint8 tensor; its pairs are emitted in a seeded random order
  (a full shuffle of the group, i.e. the shuffle buffer is `shuffle_buffer` frames). When the
  host's frames fit in `data.frame_cache_mb`, each shard's decoded frames stay in memory after
  its first pass (`cache()`), so later epochs decode nothing (the same batches). Epochs follow
  each other (shuffle before repeat); batches of B = global_batch // process_count pairs, with
  drop_remainder; normalisation to float32 after batching; prefetch.
- `start_step` resumes exactly: the epoch length (pairs per epoch) is known from the plan, so the
  first `start_step * B` pairs are skipped in the plan itself (whole groups are never decoded).
Memory at the paper size (384 x 1216 uint8 = 1.4 MB per frame): up to ~3 groups in flight
(one emitting, one ready, one being decoded): ~3 x shuffle_buffer x 1.4 MB (~8.6 GB at the
default 2048 frames; lower `data.shuffle_buffer` on small hosts).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Iterator

import numpy as np

from bevodom_jax import poses
from bevodom_jax.config import DataConfig
from bevodom_jax.data import example_spec as spec

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)

_TF_CONFIGURED = False


def import_tf(threads: int = 2):
  """TensorFlow for host-side input work: no GPU, `threads` intra/inter-op threads.

  The settings only take effect before TF's runtime starts; later calls keep the first ones.
  """
  global _TF_CONFIGURED
  import tensorflow as tf

  if not _TF_CONFIGURED:
    _TF_CONFIGURED = True
    try:
      tf.config.set_visible_devices([], "GPU")
    except RuntimeError:  # runtime already initialised
      pass
    if tf.config.get_visible_devices("GPU"):
      raise RuntimeError("TensorFlow sees a GPU; the input pipeline must not (initialise it via "
                         "bevodom_jax.data.input_pipeline.import_tf before any other TF use)")
    try:
      tf.config.threading.set_intra_op_parallelism_threads(max(1, threads))
      tf.config.threading.set_inter_op_parallelism_threads(max(1, threads))
    except RuntimeError:
      pass
  return tf


def _options(tf, data_cfg: DataConfig):
  opts = tf.data.Options()
  opts.deterministic = True
  # A private pool bounds tf.data's threads (an unbounded pipeline halves JAX throughput).
  opts.threading.private_threadpool_size = max(2, data_cfg.num_parallel_calls + 1)
  opts.threading.max_intra_op_parallelism = 1
  return opts


# ---------------------------------------------------------------------------------------------
# NumPy helpers (host): geometry of the targets, counter-based randomness, the pair plan.


_MASK64 = (1 << 64) - 1
_PURPOSE_SHARD_ORDER, _PURPOSE_PAIR_ORDER, _PURPOSE_LIST, _PURPOSE_PICK = 1, 2, 3, 4
_PURPOSE_MIRROR = 5


def _splitmix64(x: np.ndarray) -> np.ndarray:
  x = x + np.uint64(0x9E3779B97F4A7C15)
  x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
  x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
  return x ^ (x >> np.uint64(31))


def hash_uniform(*keys) -> np.ndarray:
  """Uniform [0, 1) floats, a pure function of the integer keys (scalars or arrays, broadcast)."""
  arrays = np.broadcast_arrays(*[np.atleast_1d(np.asarray(k, np.int64)) for k in keys])
  h = np.zeros(arrays[0].shape, np.uint64)
  with np.errstate(over="ignore"):
    for a in arrays:
      h = _splitmix64(h ^ a.astype(np.uint64))
  return (h >> np.uint64(11)).astype(np.float64) * 2.0**-53


PAIR_DIRECTIONS = ("both", "forward")


def pair_candidates(poses_3dof: np.ndarray, data_cfg: DataConfig) -> tuple[np.ndarray, np.ndarray]:
  """Candidate partners among frames `f64[n, 3]` (x, y, yaw): `near, rot bool[n, n]` (row i).

  near: j != i (j > i for `pair_direction="forward"`; |j - i| <= pair_max_frames when set) with
  planar distance in [pair_min_dist_m, pair_max_dist_m];
  rot: the same partners within pair_max_dist_m (min ignored) with |wrap(yaw_j - yaw_i)| in
  [rotation_min_deg, rotation_max_deg]. Same rule as the NumPy twin
  `bevodom_jax.reference.pairs.train_pair_candidates`.
  """
  p = np.asarray(poses_3dof, np.float64)
  dist = np.hypot(p[None, :, 0] - p[:, None, 0], p[None, :, 1] - p[:, None, 1])  # [i, j]
  if data_cfg.pair_direction not in PAIR_DIRECTIONS:
    raise ValueError(f"data.pair_direction: expected one of {PAIR_DIRECTIONS}, got "
                     f"{data_cfg.pair_direction!r}")
  i, j = np.arange(len(p))[:, None], np.arange(len(p))[None, :]
  allowed = j > i if data_cfg.pair_direction == "forward" else j != i
  if data_cfg.pair_max_frames < 0:
    raise ValueError(f"data.pair_max_frames: expected >= 0 (0: no limit), got "
                     f"{data_cfg.pair_max_frames}")
  if data_cfg.pair_max_frames:
    allowed &= np.abs(j - i) <= data_cfg.pair_max_frames
  within = allowed & (dist <= data_cfg.pair_max_dist_m)
  near = within & (dist >= data_cfg.pair_min_dist_m)
  dyaw = np.abs(poses.wrap_yaw(p[None, :, 2] - p[:, None, 2]))  # [i, j] rad
  rot = within & (dyaw >= np.deg2rad(data_cfg.rotation_min_deg)) & (
      dyaw <= np.deg2rad(data_cfg.rotation_max_deg))
  return near, rot


def sample_partners(near: np.ndarray, rot: np.ndarray, rotation_prob: float, u_list: np.ndarray,
                    u_pick: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Partner j of every frame (-1: none) and whether it came from the rotation list.

  `u_list`, `u_pick f64[n]` uniforms; the list is "rot" when non-empty and u_list < rotation_prob.
  """
  n_near, n_rot = near.sum(1), rot.sum(1)
  from_rot = (n_rot > 0) & ((u_list < rotation_prob) | (n_near == 0))
  chosen = np.where(from_rot[:, None], rot, near)
  count = np.where(from_rot, n_rot, n_near)
  k = np.minimum((u_pick * count).astype(np.int64), np.maximum(count - 1, 0))
  j = np.argmax(np.cumsum(chosen, 1) > k[:, None], 1)
  return np.where(count > 0, j, -1), from_rot & (count > 0)


def chain_walks(partner: np.ndarray, from_rot: np.ndarray, length: int,
                u_order: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Chains of `length` consecutive pairs through one shard's partner draw (`data.pair_chain_
  length`): frame a, partner(a), partner(partner(a)), ...

  Every frame whose walk has `length` steps is a candidate start; in the order of `u_order`
  (f64[n], the epoch's uniforms) one candidate in `length` is kept, so an epoch holds about one
  pair per frame, as without chains. Returns (i64[m, length + 1] the frames of each chain,
  bool[m, length] whether each step came from the rotation list, i64[m] the start frames).
  """
  n = len(partner)
  frames = [np.arange(n)]
  complete = np.ones(n, bool)
  for _ in range(length):
    step = np.where(complete, partner[frames[-1]], -1)
    complete &= step >= 0
    frames.append(np.where(complete, step, 0))
  walk = np.stack(frames, 1)  # [n, length + 1]
  starts = np.flatnonzero(complete)
  starts = starts[np.argsort(u_order[starts], kind="stable")][::length]
  return walk[starts], from_rot[walk[starts, :-1]], starts


@dataclasses.dataclass(frozen=True)
class _Shard:
  file: str
  seq_id: int
  first_frame: int
  num_frames: int
  near: np.ndarray
  rot: np.ndarray
  frame_index: np.ndarray  # i64[n]
  valid: np.ndarray  # bool[n]: has at least one candidate
  turning: np.ndarray  # bool[n]: has a rotation-list candidate (`data.rotation_repeat`)


@dataclasses.dataclass(frozen=True)
class _Group:
  files: tuple[str, ...]
  pairs: np.ndarray  # i32[P, 2] local frame indices in the group's concatenated frames
  from_rot: np.ndarray  # bool[P]
  mirror: np.ndarray  # bool[P]: the pair is seen mirrored left-right (`data.mirror_prob`)


class TrainPlan:
  """The host's training stream as (epoch, group, pairs), deterministic in (seed, epoch)."""

  def __init__(self, info: spec.DatasetInfo, data_cfg: DataConfig, *, seed: int,
               process_index: int = 0, process_count: int = 1):
    if not 0 <= process_index < process_count:
      raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    if not 0.0 <= data_cfg.mirror_prob <= 1.0:
      raise ValueError(f"data.mirror_prob: expected a probability in [0, 1], got "
                       f"{data_cfg.mirror_prob}")
    if data_cfg.pair_chain_length < 1:
      raise ValueError(f"data.pair_chain_length: expected >= 1, got "
                       f"{data_cfg.pair_chain_length}")
    if data_cfg.rotation_repeat < 0:
      raise ValueError(f"data.rotation_repeat: expected >= 0, got {data_cfg.rotation_repeat}")
    if data_cfg.rotation_repeat and data_cfg.pair_chain_length > 1:
      raise ValueError(f"data.rotation_repeat={data_cfg.rotation_repeat} (turn oversampling) "
                       f"cannot be combined with data.pair_chain_length="
                       f"{data_cfg.pair_chain_length} (frame sharing): set data.rotation_repeat=0")
    shards = [s for name in data_cfg.train_sequences for s in info.sequence(name).shards]
    mine = shards[process_index::process_count]
    if not mine:
      raise ValueError(f"host {process_index} of {process_count} gets no shard: the training "
                       f"sequences {data_cfg.train_sequences} have only {len(shards)} shards")
    self.data_cfg = data_cfg
    self.seed = int(seed)
    self.shards: list[_Shard] = []
    for s in mine:
      seq = info.sequence(s.sequence)
      lo, hi = s.first_frame, s.first_frame + s.num_frames
      near, rot = pair_candidates(seq.ego_poses_3dof[lo:hi], data_cfg)
      self.shards.append(_Shard(s.file, seq.id, lo, s.num_frames, near, rot,
                                np.arange(lo, hi, dtype=np.int64), near.any(1) | rot.any(1),
                                rot.any(1)))
    self.examples_per_epoch = int(sum(s.valid.sum() + data_cfg.rotation_repeat * s.turning.sum()
                                      for s in self.shards))
    if self.examples_per_epoch == 0:
      raise ValueError(
          f"no training pairs: no frame of {data_cfg.train_sequences} has another frame within "
          f"[{data_cfg.pair_min_dist_m}, {data_cfg.pair_max_dist_m}] m in its shard")
    self.max_shard_frames = max(s.num_frames for s in self.shards)
    self.group_shards = max(1, data_cfg.shuffle_buffer // self.max_shard_frames)
    self.group_frames = self.group_shards * self.max_shard_frames
    if data_cfg.pair_chain_length > 1:  # chain epochs differ in length; this is epoch 0's
      self.examples_per_epoch = sum(len(g.pairs) for g in self.epoch(0))
      if self.examples_per_epoch == 0:
        raise ValueError(f"no training chains: no frame of {data_cfg.train_sequences} starts "
                         f"{data_cfg.pair_chain_length} consecutive pairs in its shard "
                         "(data.pair_chain_length)")

  @property
  def files(self) -> list[str]:
    return [s.file for s in self.shards]

  @property
  def shard_frames(self) -> dict[str, int]:
    return {s.file: s.num_frames for s in self.shards}

  def epoch(self, epoch: int) -> list[_Group]:
    order = np.argsort(hash_uniform(self.seed, epoch, _PURPOSE_SHARD_ORDER,
                                    [s.seq_id for s in self.shards],
                                    [s.first_frame for s in self.shards]), kind="stable")
    groups = []
    for g0 in range(0, len(order), self.group_shards):
      members = [self.shards[k] for k in order[g0:g0 + self.group_shards]]
      pairs, from_rot, mirror, keys = [], [], [], []
      offset = 0
      chain = self.data_cfg.pair_chain_length
      for s in members:
        u = [hash_uniform(self.seed, epoch, purpose, s.seq_id, s.frame_index)
             for purpose in (_PURPOSE_LIST, _PURPOSE_PICK, _PURPOSE_PAIR_ORDER, _PURPOSE_MIRROR)]
        j, rot = sample_partners(s.near, s.rot, self.data_cfg.rotation_prob, u[0], u[1])
        if chain == 1:
          # Draw r = 0: every frame; r = 1..R (turn oversampling): frames with a rotation-list
          # candidate draw again by the same rule, from their own hashes.
          for r in range(self.data_cfg.rotation_repeat + 1):
            if r:
              u = [hash_uniform(self.seed, epoch, purpose, s.seq_id, s.frame_index, r)
                   for purpose in (_PURPOSE_LIST, _PURPOSE_PICK, _PURPOSE_PAIR_ORDER,
                                   _PURPOSE_MIRROR)]
              j, rot = sample_partners(s.near, s.rot, self.data_cfg.rotation_prob, u[0], u[1])
            i = np.flatnonzero((j >= 0) & (s.turning if r else True))
            pairs.append(np.stack([i + offset, j[i] + offset], 1)[:, None])  # [P, 1, 2]
            from_rot.append(rot[i][:, None])
            mirror.append(u[3][i] < self.data_cfg.mirror_prob)
            keys.append(u[2][i])
        else:
          walk, rot_steps, start = chain_walks(j, rot, chain, u[2])
          pairs.append(np.stack([walk[:, :-1], walk[:, 1:]], -1) + offset)  # [P, L, 2]
          from_rot.append(rot_steps)
          mirror.append(u[3][start] < self.data_cfg.mirror_prob)  # one flag per chain
          keys.append(u[2][start])
        offset += s.num_frames
      perm = np.argsort(np.concatenate(keys), kind="stable")  # chains stay whole
      groups.append(_Group(
          tuple(s.file for s in members),
          np.concatenate(pairs).astype(np.int32)[perm].reshape(-1, 2),
          np.concatenate(from_rot)[perm].reshape(-1),
          np.repeat(np.concatenate(mirror)[perm], chain)))
    return groups

  def stream(self, start_example: int = 0) -> Iterator[_Group]:
    """Groups from global example `start_example` on (the first group cut to start there)."""
    if self.data_cfg.pair_chain_length == 1:  # every epoch has examples_per_epoch pairs
      epoch, skip = divmod(int(start_example), self.examples_per_epoch)
    else:  # chain epochs differ in length: counted from epoch 0 below
      epoch, skip = 0, int(start_example)
    while True:
      for g in self.epoch(epoch):
        if skip >= len(g.pairs):
          skip -= len(g.pairs)
          continue
        yield (_Group(g.files, g.pairs[skip:], g.from_rot[skip:], g.mirror[skip:]) if skip
               else g)
        skip = 0
      epoch += 1


# ---------------------------------------------------------------------------------------------
# TF graph pieces.


def _feature_description(tf):
  desc = {}
  for f in spec.FEATURES:
    if f.dtype in ("bytes", "float64"):
      desc[f.name] = tf.io.FixedLenFeature([], tf.string)
    elif f.dtype == "int64":
      desc[f.name] = tf.io.FixedLenFeature([f.size], tf.int64)
    else:
      desc[f.name] = tf.io.FixedLenFeature([f.size], tf.float32)
  return desc


def _float64(tf, raw, shape):
  return tf.reshape(tf.io.decode_raw(raw, tf.float64, little_endian=True), shape)


def _decode_fn(tf, image_hw: tuple[int, int],
               image_rows: tuple[float, float] = (0.0, 1.0)) -> Callable:
  """serialized Example -> frame dict at `image_hw` (uint8 image; K resized, pixel centres), from
  the rows [top, bottom) x height of the recorded frame (`data.image_rows`)."""
  desc = _feature_description(tf)
  h, w = image_hw
  top_frac, bottom_frac = (float(v) for v in image_rows)
  if not 0.0 <= top_frac < bottom_frac <= 1.0:
    raise ValueError(f"data.image_rows: expected 0 <= top < bottom <= 1, got {image_rows}")
  whole = top_frac == 0.0 and bottom_frac == 1.0

  def decode(serialized):
    ex = tf.io.parse_single_example(serialized, desc)
    img = tf.io.decode_png(ex["image/png"], channels=3)  # uint8 RGB [H0, W0, 3]
    h0, w0 = ex["image/height"][0], ex["image/width"][0]
    tf.debugging.assert_equal(tf.shape(img, out_type=tf.int64)[:2], tf.stack([h0, w0]),
                              message="decoded PNG size != image/height, image/width")

    def resize():  # bilinear, half-pixel centres (cv2.INTER_LINEAR geometry), rounded to uint8
      out = tf.image.resize(img, (h, w), method="bilinear", antialias=False)
      return tf.cast(tf.clip_by_value(tf.round(out), 0.0, 255.0), tf.uint8)

    K0 = tf.cast(tf.reshape(ex["camera/K"], (3, 3)), tf.float64)
    if not whole:  # keep rows [top, bottom): v -> v - top
      top = tf.cast(tf.round(top_frac * tf.cast(h0, tf.float64)), tf.int64)
      bottom = tf.cast(tf.round(bottom_frac * tf.cast(h0, tf.float64)), tf.int64)
      img = img[top:bottom]
      h0 = bottom - top
      K0 = K0 - tf.cast(top, tf.float64) * tf.constant([[0, 0, 0], [0, 0, 1.0], [0, 0, 0]],
                                                        tf.float64)
    same = tf.logical_and(tf.equal(h0, h), tf.equal(w0, w))
    img = tf.cond(same, lambda: tf.ensure_shape(img, (h, w, 3)), resize)
    # u' = (u + 0.5) s - 0.5: K' = S @ K with S = [[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2]].
    sx = tf.cast(w, tf.float64) / tf.cast(w0, tf.float64)
    sy = tf.cast(h, tf.float64) / tf.cast(h0, tf.float64)
    scale = tf.stack([tf.stack([sx, 0.0 * sx, 0.5 * sx - 0.5]),
                      tf.stack([0.0 * sy, sy, 0.5 * sy - 0.5]),
                      tf.constant([0.0, 0.0, 1.0], tf.float64)])
    K = tf.cast(scale @ K0, tf.float32)
    return {
        "image": img,
        "K": K,
        "cam_to_ego": tf.reshape(ex["camera/cam_to_ego"], (4, 4)),
        "pose": _float64(tf, ex["pose/ego"], (4, 4)),
        "pose_3dof": _float64(tf, ex["pose/ego_3dof"], (3,)),
        "seq_id": tf.cast(ex["sequence/id"][0], tf.int32),
        "frame_index": tf.cast(ex["frame/index"][0], tf.int32),
    }

  return decode


def _empty_frame(tf, image_hw):
  h, w = image_hw
  return {"image": tf.zeros((h, w, 3), tf.uint8), "K": tf.eye(3), "cam_to_ego": tf.eye(4),
          "pose": tf.eye(4, dtype=tf.float64), "pose_3dof": tf.zeros(3, tf.float64),
          "seq_id": tf.constant(-1, tf.int32), "frame_index": tf.constant(-1, tf.int32)}


def _pair_fn(tf) -> Callable:
  """(frames dict [F, ...], ij i32[2], mirrored bool) -> one example dict (images still uint8)."""

  def make(frames, ij, mirrored=False):
    # The TF twin of `poses.relative_3dof(p_i, p_j, wrap=poses.wrap_yaw_atan2)` and of
    # `poses.relative_pose(E_i, E_j)` (the NumPy ground truth in `sequence_ground_truth`).
    i, j = ij[0], ij[1]
    pi, pj = frames["pose_3dof"][i], frames["pose_3dof"][j]
    dx, dy = pi[0] - pj[0], pi[1] - pj[1]
    c, s = tf.cos(pj[2]), tf.sin(pj[2])
    dyaw = pi[2] - pj[2]
    rel_3dof = tf.stack([c * dx + s * dy, -s * dx + c * dy, tf.atan2(tf.sin(dyaw), tf.cos(dyaw))])
    ei, ej = frames["pose"][i], frames["pose"][j]
    rj_t = tf.transpose(ej[:3, :3])
    inv_ej = tf.concat([tf.concat([rj_t, -rj_t @ ej[:3, 3:]], 1),
                        tf.constant([[0.0, 0.0, 0.0, 1.0]], tf.float64)], 0)
    example = {
        "images": tf.gather(frames["image"], ij),
        "K": frames["K"][i],
        "cam_to_ego": frames["cam_to_ego"][i],
        "rel_3dof": tf.cast(rel_3dof, tf.float32),
        "rel_6dof": tf.cast(inv_ej @ ei, tf.float32),
        "seq_id": frames["seq_id"][i],
        "frame_ids": tf.stack([frames["frame_index"][i], frames["frame_index"][j]]),
        "mask": tf.constant(True),
    }
    return tf.cond(tf.convert_to_tensor(mirrored), lambda: _mirror_example(tf, example),
                   lambda: example)

  return make


def _mirror_example(tf, example: dict) -> dict:
  """The pair as seen in the world mirrored about the ego x-z plane (y -> -y).

  Pixel u -> W - 1 - u (pixel centres) is exactly the image of the mirrored world through the
  camera cam_to_ego' = M_e cam_to_ego M_c, K' = K with cx' = W - 1 - cx and the skew negated
  (M_e = diag(1, -1, 1, 1) in ego axes, M_c = diag(-1, 1, 1, 1) in camera axes; both have
  det -1, so cam_to_ego' is a proper rigid transform); the motion becomes M_e T M_e, i.e.
  (x, y, yaw) -> (x, -y, -yaw). Left and right turns trade places (DESIGN.md, deviation 18).
  """
  width = tf.cast(tf.shape(example["images"])[2], tf.float32)
  m_e = tf.constant(poses.MIRROR_EGO, tf.float32)
  m_c = tf.constant(poses.MIRROR_CAM, tf.float32)
  K = example["K"]
  K = tf.tensor_scatter_nd_update(K, [[0, 1], [0, 2]], [-K[0, 1], width - 1.0 - K[0, 2]])
  return dict(example,
              images=tf.reverse(example["images"], axis=[2]),
              K=K,
              cam_to_ego=m_e @ example["cam_to_ego"] @ m_c,
              rel_3dof=example["rel_3dof"] * tf.constant(poses.MIRROR_3DOF, tf.float32),
              rel_6dof=m_e @ example["rel_6dof"] @ m_e)


def _normalize_fn(tf, normalize: bool):
  """uint8 RGB -> (x / 255 - mean) / std as one multiply-add (the costliest host op at 384x1216:
  ~200 ms per 16 pairs on one core); `normalize=False` keeps uint8 (see `normalize_images`)."""
  scale = tf.constant(1.0 / (255.0 * IMAGENET_STD))
  offset = tf.constant(-IMAGENET_MEAN / IMAGENET_STD)

  def fn(batch):
    if normalize:
      batch = dict(batch, images=tf.cast(batch["images"], tf.float32) * scale + offset)
    return batch

  return fn


def normalize_images(images):
  """`u8[..., 3]` RGB -> `f32[..., 3]` ImageNet-normalised, in jnp (on device).

  For batches from `train_dataset(..., normalize=False)`: the same values as the host path
  (x * 1 / (255 std) - mean / std in float32) at a quarter of the host->device bytes.
  """
  import jax.numpy as jnp  # here only: the dataset build (data_prep) imports this module JAX-free

  scale = jnp.asarray(1.0 / (255.0 * IMAGENET_STD), jnp.float32)
  offset = jnp.asarray(-IMAGENET_MEAN / IMAGENET_STD, jnp.float32)
  return images.astype(jnp.float32) * scale + offset


class _NumpyIterator:
  """Iterator of NumPy batch dicts with the plan's numbers attached."""

  def __init__(self, dataset, **attrs):
    self._it = dataset.as_numpy_iterator()
    for k, v in attrs.items():
      setattr(self, k, v)

  def __iter__(self):
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    return next(self._it)


def train_dataset(tfrecord_root: str, data_cfg: DataConfig, *, global_batch: int, seed: int,
                  process_index: int = 0, process_count: int = 1, start_step: int = 0,
                  normalize: bool = True) -> Iterator[dict[str, np.ndarray]]:
  """Endless iterator of training batches (B = global_batch // process_count pairs per host).

  The stream from `start_step` equals the stream from 0 with the first `start_step` batches
  dropped. The iterator has `examples_per_epoch` and `files` (this host's shards) attributes.
  `normalize=False`: `images` stay `u8[B, 2, H, W, 3]` (normalise on device, `normalize_images`).
  """
  if global_batch % process_count:
    raise ValueError(f"global_batch {global_batch} is not divisible by process_count "
                     f"{process_count}")
  batch = global_batch // process_count
  if batch < 1:
    raise ValueError(f"global_batch {global_batch} < process_count {process_count}")
  if batch % data_cfg.pair_chain_length:
    raise ValueError(f"data.pair_chain_length {data_cfg.pair_chain_length} must divide the "
                     f"per-host batch {batch} (train.batch_size {global_batch} / "
                     f"{process_count} hosts)")
  if data_cfg.frame_cache_mb < 0:
    raise ValueError(f"data.frame_cache_mb: expected >= 0 (0: no cache), got "
                     f"{data_cfg.frame_cache_mb}")
  info = spec.read_manifest(tfrecord_root)
  plan = TrainPlan(info, data_cfg, seed=seed, process_index=process_index,
                   process_count=process_count)
  tf = import_tf(data_cfg.num_parallel_calls)
  start_example = int(start_step) * batch
  group_frames = plan.group_frames

  def groups():
    for g in plan.stream(start_example):
      n = sum(s.num_frames for s in plan.shards if s.file in g.files)
      yield {"files": np.array(g.files, dtype=object), "pad": np.int64(group_frames - n),
             # (i, j, mirrored) per pair
             "pairs": np.concatenate([g.pairs, g.mirror[:, None].astype(np.int32)], 1)}

  sig = {"files": tf.TensorSpec([None], tf.string), "pad": tf.TensorSpec([], tf.int64),
         "pairs": tf.TensorSpec([None, 3], tf.int32)}
  decode = _decode_fn(tf, tuple(data_cfg.image_hw), tuple(data_cfg.image_rows))
  empty = _empty_frame(tf, tuple(data_cfg.image_hw))

  def records(g):  # the group's frames in order, then empty records up to `group_frames`
    pad = tf.data.Dataset.from_tensors(tf.constant(b"")).repeat(g["pad"])
    return tf.data.TFRecordDataset(g["files"]).concatenate(pad)

  def decode_or_empty(serialized):
    return tf.cond(tf.strings.length(serialized) > 0, lambda: decode(serialized), lambda: empty)

  h, w = data_cfg.image_hw
  cache_mb = sum(s.num_frames for s in plan.shards) * h * w * 3 / 2**20
  frame_cache = cache_mb <= data_cfg.frame_cache_mb
  if frame_cache:
    # One decoded source per shard, cached in memory after its first pass and repeated; a group
    # takes each of its shards' frames in order (one whole pass), then the empty frames, so the
    # frames are those of the decoding path below and later epochs decode nothing.
    source_of, shard_frames = {f: k for k, f in enumerate(plan.files)}, plan.shard_frames
    sources = [tf.data.TFRecordDataset(f)
               .map(decode, num_parallel_calls=data_cfg.num_parallel_calls, deterministic=True)
               .cache().repeat() for f in plan.files]
    sources.append(tf.data.Dataset.from_tensors(empty).repeat())

    def choices():  # per group: the source of each of its `group_frames` frames
      for g in groups():
        ks = [np.full(shard_frames[f], source_of[f]) for f in g["files"]]
        yield np.concatenate(ks + [np.full(g["pad"], len(plan.files))]).astype(np.int64)

    choice = tf.data.Dataset.from_generator(
        choices, output_signature=tf.TensorSpec([group_frames], tf.int64)).unbatch()
    frames = tf.data.Dataset.choose_from_datasets(sources, choice)
    # choose_from_datasets rewrites `choice` into a new graph that does not keep its Python
    # generator alive: the iterator holds it, else a garbage collection ends the stream with
    # "Could not find callback with key=pyfunc_N".
    keep_alive = (choice,)
  else:
    keep_alive = ()
    frames = (tf.data.Dataset.from_generator(groups, output_signature=sig)
              .flat_map(records)
              .map(decode_or_empty, num_parallel_calls=data_cfg.num_parallel_calls,
                   deterministic=True))
  frames = frames.batch(group_frames, drop_remainder=True).prefetch(1)
  pair_lists = tf.data.Dataset.from_generator(groups, output_signature=sig).map(
      lambda g: g["pairs"])
  make_pair = _pair_fn(tf)

  def pairs_of(group, pair_list):
    return tf.data.Dataset.from_tensor_slices(pair_list).map(
        lambda ijm: make_pair(group, ijm[:2], ijm[2] > 0))

  ds = (tf.data.Dataset.zip(frames, pair_lists)
        .flat_map(pairs_of)
        .batch(batch, drop_remainder=True)
        .map(_normalize_fn(tf, normalize), num_parallel_calls=data_cfg.num_parallel_calls,
             deterministic=True)
        .prefetch(max(1, data_cfg.prefetch)))
  ds = ds.with_options(_options(tf, data_cfg))
  return _NumpyIterator(ds, examples_per_epoch=plan.examples_per_epoch, files=plan.files,
                        batch_size=batch, plan=plan, frame_cache=frame_cache,
                        frame_cache_mb=round(cache_mb, 1), _keep_alive=keep_alive)


# ---------------------------------------------------------------------------------------------
# Evaluation.


@dataclasses.dataclass(frozen=True)
class EvalData:
  """Ordered consecutive pairs of one sequence subsampled by `frame_step`.

  Iterating yields `num_batches` batch dicts (the last padded by repeating its last pair, with
  `mask` False). Metadata of the M + 1 evaluated frames: `frame_indices i64[M+1]`,
  `timestamps f64[M+1]`, `ego_poses f64[M+1, 4, 4]`, `ego_poses_3dof f64[M+1, 3]`;
  `rel_3dof f64[M, 3]` the ground truth of the M pairs.
  """

  sequence: str
  seq_id: int
  frame_step: int
  batch_size: int
  num_pairs: int
  num_batches: int
  frame_indices: np.ndarray
  timestamps: np.ndarray
  ego_poses: np.ndarray
  ego_poses_3dof: np.ndarray
  rel_3dof: np.ndarray
  _make: Callable[[], Iterator[dict[str, np.ndarray]]] = dataclasses.field(repr=False)

  def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
    return self._make()


def sequence_ground_truth(tfrecord_root: str, sequence: str, frame_step: int = 1
                          ) -> dict[str, np.ndarray]:
  """GT of frames 0, step, 2 step, ... of `sequence` (from the manifest; no image is read).

  Returns `frame_indices i64[M+1]`, `timestamps f64[M+1]`, `ego_poses f64[M+1, 4, 4]`,
  `ego_poses_3dof f64[M+1, 3]`, `rel_3dof f64[M, 3]` (consecutive pairs, T_{k+1<-k}).
  """
  if frame_step < 1:
    raise ValueError(f"frame_step must be >= 1, got {frame_step}")
  seq = spec.read_manifest(tfrecord_root).sequence(sequence)
  idx = np.arange(0, seq.num_frames, frame_step, dtype=np.int64)
  p3 = seq.ego_poses_3dof[idx]
  return {"frame_indices": idx, "timestamps": seq.times[idx], "ego_poses": seq.ego_poses[idx],
          "ego_poses_3dof": p3,
          "rel_3dof": poses.relative_3dof(p3[:-1], p3[1:], wrap=poses.wrap_yaw_atan2)}


def mean_motion(tfrecord_root: str, sequences: tuple[str, ...] | list[str],
                frame_step: int = 1) -> np.ndarray:
  """Mean x, y, yaw `f64[3]` of consecutive `frame_step` pairs over `sequences` (training
  sequences for the mean-motion baseline)."""
  rel = [sequence_ground_truth(tfrecord_root, s, frame_step)["rel_3dof"] for s in sequences]
  rel = np.concatenate(rel)
  if not len(rel):
    raise ValueError(f"sequences {list(sequences)} have no pair at frame_step {frame_step}")
  return rel.mean(0)


def eval_dataset(tfrecord_root: str, data_cfg: DataConfig, sequence: str, *, batch_size: int,
                 frame_step: int, normalize: bool = True) -> EvalData:
  """Ordered pairs (0, s), (s, 2s), ... of `sequence` at `data_cfg.image_hw`, `s = frame_step`.

  `normalize` as in `train_dataset`.
  """
  if batch_size < 1:
    raise ValueError(f"batch_size must be >= 1, got {batch_size}")
  info = spec.read_manifest(tfrecord_root)
  seq = info.sequence(sequence)
  gt = sequence_ground_truth(tfrecord_root, sequence, frame_step)
  num_pairs = len(gt["frame_indices"]) - 1
  if num_pairs < 1:
    raise ValueError(f"sequence {sequence!r}: {seq.num_frames} frames give no pair at "
                     f"frame_step {frame_step}")
  num_batches = -(-num_pairs // batch_size)
  files = [s.file for s in seq.shards]

  def make() -> Iterator[dict[str, np.ndarray]]:
    tf = import_tf(data_cfg.num_parallel_calls)
    index_desc = {"frame/index": tf.io.FixedLenFeature([1], tf.int64)}
    decode = _decode_fn(tf, tuple(data_cfg.image_hw), tuple(data_cfg.image_rows))
    make_pair = _pair_fn(tf)
    pair01 = tf.constant([0, 1], tf.int32)

    def keep(serialized):
      return tf.equal(tf.io.parse_single_example(serialized, index_desc)["frame/index"][0]
                      % frame_step, 0)

    def pad(b):  # repeat the last real pair up to batch_size; mask the copies
      n = tf.shape(b["mask"])[0]
      take = tf.minimum(tf.range(batch_size), n - 1)
      out = {k: tf.gather(v, take) for k, v in b.items()}
      out["mask"] = tf.range(batch_size) < n
      return out

    ds = (tf.data.TFRecordDataset(files)
          .filter(keep)
          .map(decode, num_parallel_calls=data_cfg.num_parallel_calls, deterministic=True)
          .window(2, shift=1, drop_remainder=True)
          .flat_map(lambda w: tf.data.Dataset.zip(w).batch(2))
          .map(lambda frames: make_pair(frames, pair01))
          .batch(batch_size)
          .map(pad)
          .map(_normalize_fn(tf, normalize), num_parallel_calls=data_cfg.num_parallel_calls,
               deterministic=True)
          .prefetch(max(1, data_cfg.prefetch))
          .with_options(_options(tf, data_cfg)))
    return ds.as_numpy_iterator()

  return EvalData(sequence=sequence, seq_id=seq.id, frame_step=frame_step, batch_size=batch_size,
                  num_pairs=num_pairs, num_batches=num_batches, _make=make, **gt)


# ---------------------------------------------------------------------------------------------
# Benchmark.


def benchmark_pipeline(tfrecord_root: str, data_cfg: DataConfig, *, global_batch: int = 16,
                       num_batches: int = 20, warmup_batches: int = 2, seed: int = 0,
                       normalize: bool = True) -> dict[str, Any]:
  """Times the training stream on this host: examples (pairs) per second after a warm-up."""
  it = train_dataset(tfrecord_root, data_cfg, global_batch=global_batch, seed=seed,
                     normalize=normalize)
  t0 = time.perf_counter()
  for _ in range(warmup_batches):
    next(it)
  t1 = time.perf_counter()
  times = []
  for _ in range(num_batches):
    t = time.perf_counter()
    next(it)
    times.append(time.perf_counter() - t)
  total = time.perf_counter() - t1
  return {"image_hw": list(data_cfg.image_hw), "global_batch": global_batch,
          "host_normalize": normalize,
          "num_batches": num_batches, "num_parallel_calls": data_cfg.num_parallel_calls,
          "shuffle_buffer_frames": it.plan.group_frames,
          "warmup_s": round(t1 - t0, 3), "seconds": round(total, 3),
          "examples_per_s": round(num_batches * global_batch / total, 2),
          "median_batch_s": round(float(np.median(times)), 4)}
