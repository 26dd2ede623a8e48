"""NumPy twin of the pair rules of `bevodom_jax.data.input_pipeline`: training-pair candidates
and sampling, evaluation pairs (host side; tests/test_input_pipeline.py checks
`pair_candidates` against `train_pair_candidates`).

The authors' rule (docs/reference.md §6): per frame i, a list of frames within the distance band
("nearby") and a list of large-rotation frames; idx1 is drawn over frames that have a candidate,
idx2 from the rotation list with probability p when both lists are non-empty, else from whichever
is non-empty. Their pickled lists are not released, so they are rebuilt here from the planar GT.
Evaluation pairs are consecutive pairs of the sequence subsampled every `step` frames
(docs/reference.md §7).
"""

from __future__ import annotations

import numpy as np

from bevodom_jax import poses as poses_lib

# Rows per block of the chunked distance computation: 512 x 5000 x 8 B = 20 MB per temporary.
_ROW_BLOCK = 512


def train_pair_candidates(ego_3dof: np.ndarray, *, min_dist: float, max_dist: float,
                          rot_min_deg: float, rot_max_deg: float, max_gap: int | None = None,
                          forward_only: bool = False) -> tuple[list[np.ndarray], list[np.ndarray]]:
  """Candidate partners j of every frame i (both directions, j != i; j > i if `forward_only`).

  Args:
    ego_3dof: f64[N, 3] planar ego poses (x, y, yaw) of one sequence.
    min_dist, max_dist: planar distance band in metres, inclusive: near = min <= |p_j - p_i| <= max.
    rot_min_deg, rot_max_deg: yaw band, inclusive: rot = rot_min <= |wrap(yaw_j - yaw_i)| <= rot_max
      and |p_j - p_i| <= max_dist (the large-rotation list ignores min_dist).
    max_gap: if set, only |j - i| <= max_gap (keeps revisits of the same place out).
  Returns:
    (near, rot): two lists of N sorted i64[M_i] arrays of frame indices.
  """
  poses = np.asarray(ego_3dof, np.float64)
  if poses.ndim != 2 or poses.shape[1] != 3:
    raise ValueError(f"ego_3dof: expected f64[N, 3] (x, y, yaw), got shape {poses.shape}")
  if not (0 <= min_dist <= max_dist):
    raise ValueError(f"distance band: expected 0 <= min_dist <= max_dist, got [{min_dist}, {max_dist}]")
  if not (0 <= rot_min_deg <= rot_max_deg):
    raise ValueError(f"rotation band: expected 0 <= min <= max degrees, got [{rot_min_deg}, {rot_max_deg}]")
  if max_gap is not None and max_gap < 1:
    raise ValueError(f"max_gap: expected >= 1 or None, got {max_gap}")
  n = len(poses)
  rot_lo, rot_hi = np.deg2rad(rot_min_deg), np.deg2rad(rot_max_deg)
  near: list[np.ndarray] = []
  rot: list[np.ndarray] = []
  for start in range(0, n, _ROW_BLOCK):
    stop = min(n, start + _ROW_BLOCK)
    # Columns that can pass the gap test for any row of this block.
    c0 = 0 if max_gap is None else max(0, start - max_gap)
    c1 = n if max_gap is None else min(n, stop + max_gap)
    rows = poses[start:stop, None, :]  # [R, 1, 3]
    cols = poses[None, c0:c1, :]  # [1, C, 3]
    dist = np.hypot(cols[..., 0] - rows[..., 0], cols[..., 1] - rows[..., 1])  # [R, C]
    dyaw = np.abs(poses_lib.wrap_yaw(cols[..., 2] - rows[..., 2]))  # [R, C]
    i_idx = np.arange(start, stop)[:, None]
    j_idx = np.arange(c0, c1)[None, :]
    allowed = j_idx > i_idx if forward_only else j_idx != i_idx
    if max_gap is not None:
      allowed &= np.abs(j_idx - i_idx) <= max_gap
    within = allowed & (dist <= max_dist)
    near_mask = within & (dist >= min_dist)
    rot_mask = within & (dyaw >= rot_lo) & (dyaw <= rot_hi)
    for r in range(stop - start):
      near.append(np.flatnonzero(near_mask[r]).astype(np.int64) + c0)
      rot.append(np.flatnonzero(rot_mask[r]).astype(np.int64) + c0)
  return near, rot


def sample_train_pairs(near: list[np.ndarray], rot: list[np.ndarray], rotation_prob: float,
                       rng: np.random.Generator, num: int) -> np.ndarray:
  """i64[num, 2] (idx1, idx2) pairs by the authors' rule (docs/reference.md §6).

  idx1 is uniform over the frames with at least one candidate (the authors resample idx1 when
  both lists are empty, which gives the same distribution); idx2 comes from `rot[idx1]` with
  probability `rotation_prob` when both lists are non-empty, else from the non-empty one, uniform
  within the chosen list.
  """
  if len(near) != len(rot):
    raise ValueError(f"near and rot must have one list per frame, got {len(near)} and {len(rot)}")
  if not 0.0 <= rotation_prob <= 1.0:
    raise ValueError(f"rotation_prob: expected a probability in [0, 1], got {rotation_prob}")
  near_len = np.array([len(a) for a in near], np.int64)
  rot_len = np.array([len(a) for a in rot], np.int64)
  valid = np.flatnonzero((near_len > 0) | (rot_len > 0))
  if valid.size == 0:
    raise ValueError("no frame has a candidate partner: widen the distance or rotation band")
  empty = np.zeros(0, np.int64)
  near_flat = np.concatenate([np.asarray(a, np.int64) for a in near] + [empty])
  rot_flat = np.concatenate([np.asarray(a, np.int64) for a in rot] + [empty])
  near_off = np.concatenate([[0], np.cumsum(near_len)[:-1]])
  rot_off = np.concatenate([[0], np.cumsum(rot_len)[:-1]])

  idx1 = valid[rng.integers(0, valid.size, size=num)]
  has_near, has_rot = near_len[idx1] > 0, rot_len[idx1] > 0
  use_rot = np.where(has_near & has_rot, rng.random(num) < rotation_prob, has_rot)
  lengths = np.where(use_rot, rot_len[idx1], near_len[idx1])
  pick = np.minimum((rng.random(num) * lengths).astype(np.int64), lengths - 1)
  idx2 = np.empty(num, np.int64)
  idx2[use_rot] = rot_flat[rot_off[idx1[use_rot]] + pick[use_rot]]
  idx2[~use_rot] = near_flat[near_off[idx1[~use_rot]] + pick[~use_rot]]
  return np.stack([idx1, idx2], axis=1)


def eval_pairs(num_frames: int, step: int) -> np.ndarray:
  """i64[M, 2] consecutive pairs (0, s), (s, 2s), ... of the sequence subsampled every `step`."""
  if step < 1:
    raise ValueError(f"step: expected >= 1, got {step}")
  if num_frames < 0:
    raise ValueError(f"num_frames: expected >= 0, got {num_frames}")
  frames = np.arange(0, num_frames, step, dtype=np.int64)
  return np.stack([frames[:-1], frames[1:]], axis=1)
