"""Training-pair candidates and sampling, evaluation pairs (bevodom_jax.reference.pairs)."""

import math

import numpy as np
import pytest

from bevodom_jax.reference import pairs


def _drive(n, seed=0):
  """A planar path with turns and a revisit: f64[n, 3] (x, y, yaw)."""
  rng = np.random.default_rng(seed)
  yaw = np.cumsum(np.where(rng.random(n) < 0.1, rng.normal(0, 0.25, n), rng.normal(0, 0.01, n)))
  step = rng.uniform(0.0, 1.2, n)
  x, y = np.cumsum(step * np.cos(yaw)), np.cumsum(step * np.sin(yaw))
  poses = np.column_stack([x, y, np.arctan2(np.sin(yaw), np.cos(yaw))])
  poses[n // 2:, :2] = poses[: n - n // 2, :2] + 0.5  # second half revisits the first
  return poses


def _loop_reference(poses, min_d, max_d, rmin, rmax, max_gap):
  near, rot = [], []
  for i in range(len(poses)):
    ni, ri = [], []
    for j in range(len(poses)):
      if j == i or (max_gap is not None and abs(j - i) > max_gap):
        continue
      d = math.hypot(poses[j, 0] - poses[i, 0], poses[j, 1] - poses[i, 1])
      dyaw = abs(math.remainder(poses[j, 2] - poses[i, 2], 2 * math.pi))
      if min_d <= d <= max_d:
        ni.append(j)
      if d <= max_d and math.radians(rmin) <= dyaw <= math.radians(rmax):
        ri.append(j)
    near.append(ni)
    rot.append(ri)
  return near, rot


@pytest.mark.parametrize("max_gap", [None, 15])
@pytest.mark.parametrize("min_d", [0.0, 0.5])
def test_candidates_match_loops(max_gap, min_d):
  poses = _drive(300)
  near, rot = pairs.train_pair_candidates(poses, min_dist=min_d, max_dist=3.0, rot_min_deg=5.0,
                                          rot_max_deg=45.0, max_gap=max_gap)
  ref_near, ref_rot = _loop_reference(poses, min_d, 3.0, 5.0, 45.0, max_gap)
  assert [a.tolist() for a in near] == ref_near
  assert [a.tolist() for a in rot] == ref_rot
  assert sum(len(a) for a in rot) > 20  # the band is populated: the test can fail
  if max_gap is None:  # revisits give far-apart frame indices
    assert any((np.abs(a - i) > 100).any() for i, a in enumerate(near))


def test_candidates_across_row_blocks():
  # More frames than one block: compare against a dense N x N computation.
  poses = _drive(1300, seed=3)
  near, rot = pairs.train_pair_candidates(poses, min_dist=0.0, max_dist=2.0, rot_min_deg=2.0,
                                          rot_max_deg=30.0, max_gap=400)
  d = np.hypot(*(poses[None, :, :2] - poses[:, None, :2]).transpose(2, 0, 1))
  dyaw = np.abs(np.angle(np.exp(1j * (poses[None, :, 2] - poses[:, None, 2]))))
  idx = np.arange(len(poses))
  ok = (idx[None] != idx[:, None]) & (np.abs(idx[None] - idx[:, None]) <= 400) & (d <= 2.0)
  for i in (0, 511, 512, 513, 1024, 1299):
    assert near[i].tolist() == np.flatnonzero(ok[i]).tolist()
    rmask = ok[i] & (dyaw[i] >= math.radians(2)) & (dyaw[i] <= math.radians(30))
    assert rot[i].tolist() == np.flatnonzero(rmask).tolist()


def test_candidates_are_symmetric():
  poses = _drive(400, seed=5)
  near, _ = pairs.train_pair_candidates(poses, min_dist=0.0, max_dist=3.0, rot_min_deg=15,
                                        rot_max_deg=45)
  edges = {(i, int(j)) for i, a in enumerate(near) for j in a}
  assert edges and all((j, i) in edges for i, j in edges)


def test_sample_follows_the_authors_rule():
  near = [np.array([1, 2]), np.array([], np.int64), np.array([5]), np.array([], np.int64),
          np.array([7, 8, 9])]
  rot = [np.array([30, 31]), np.array([40]), np.array([], np.int64), np.array([], np.int64),
         np.array([60])]
  rng = np.random.default_rng(0)
  num = 40000
  out = pairs.sample_train_pairs(near, rot, 0.7, rng, num)
  assert out.shape == (num, 2) and out.dtype == np.int64
  i1, i2 = out[:, 0], out[:, 1]
  # idx1 uniform over the frames with a candidate (frame 3 has none).
  counts = np.bincount(i1, minlength=5)
  assert counts[3] == 0
  np.testing.assert_allclose(counts[[0, 1, 2, 4]] / num, 0.25, atol=0.015)
  for i in range(5):
    sel = i2[i1 == i]
    allowed = set(near[i].tolist()) | set(rot[i].tolist())
    assert set(sel.tolist()) <= allowed
  # Both lists non-empty: rotation list with p = 0.7; single list: always that one.
  for i in (0, 4):
    sel = i2[i1 == i]
    frac = np.isin(sel, rot[i]).mean()
    assert abs(frac - 0.7) < 4 * math.sqrt(0.21 / len(sel))
  assert np.isin(i2[i1 == 1], rot[1]).all() and np.isin(i2[i1 == 2], near[2]).all()
  # Uniform within the chosen list.
  sel = i2[(i1 == 4) & ~np.isin(i2, rot[4])]
  np.testing.assert_allclose(np.bincount(sel, minlength=10)[7:] / len(sel), 1 / 3, atol=0.03)
  with pytest.raises(ValueError, match="no frame has a candidate"):
    pairs.sample_train_pairs([np.array([], np.int64)], [np.array([], np.int64)], 0.5, rng, 4)


def test_sample_rotation_prob_extremes():
  near = [np.array([1]), np.array([0])]
  rot = [np.array([5]), np.array([6])]
  rng = np.random.default_rng(1)
  assert set(pairs.sample_train_pairs(near, rot, 0.0, rng, 500)[:, 1]) == {0, 1}
  assert set(pairs.sample_train_pairs(near, rot, 1.0, rng, 500)[:, 1]) == {5, 6}


def test_eval_pairs():
  np.testing.assert_array_equal(pairs.eval_pairs(10, 3), [[0, 3], [3, 6], [6, 9]])
  np.testing.assert_array_equal(pairs.eval_pairs(4, 1), [[0, 1], [1, 2], [2, 3]])
  np.testing.assert_array_equal(pairs.eval_pairs(9, 2), [[0, 2], [2, 4], [4, 6], [6, 8]])
  assert pairs.eval_pairs(1, 2).shape == (0, 2)
  with pytest.raises(ValueError, match="step"):
    pairs.eval_pairs(10, 0)
