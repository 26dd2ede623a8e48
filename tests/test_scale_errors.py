"""`experiments.scale_errors`: per-pair scale statistics of written trajectories, by hand."""

import os

import numpy as np
import pytest

from bevodom_jax.eval import trajectory_io
from experiments import scale_errors


def _drive(steps_m):
  """Camera-0 poses (KITTI convention: z forward) of a straight drive with these step lengths."""
  poses = np.tile(np.eye(4), (len(steps_m) + 1, 1, 1))
  poses[1:, 2, 3] = np.cumsum(steps_m)
  return poses


# 20 slow pairs (0.8 m, estimated 1.0 m: 25 % too long), then 20 exact fast ones (2.0 m).
GT_STEPS = np.r_[np.full(20, 0.8), np.full(20, 2.0)]
EST_STEPS = np.r_[np.full(20, 1.0), np.full(20, 2.0)]


def test_statistics_by_hand():
  gt, est = _drive(GT_STEPS), _drive(EST_STEPS)
  d_gt, d_est, log2 = scale_errors.pair_log2_errors(gt, est, min_motion_m=0.5)
  np.testing.assert_allclose(d_gt, GT_STEPS)
  np.testing.assert_allclose(log2, np.r_[np.full(20, np.log2(1.25)), np.zeros(20)], atol=1e-12)
  bins = scale_errors.bias_by_length(d_gt, d_est)
  assert [(lo, hi, n) for lo, hi, n, _ in bins] == [(0.6, 0.9, 20), (1.8, 2.1, 20)]
  np.testing.assert_allclose([b for *_, b in bins], [0.2, 0.0], atol=1e-12)
  ac = scale_errors.autocorrelation(log2, lags=(1, 10))
  # Two blocks of 20: lag 1 pairs differ once in 39, lag 10 ten times in 30.
  expect = {lag: np.corrcoef(log2[:-lag], log2[lag:])[0, 1] for lag in (1, 10)}
  assert ac == pytest.approx(expect) and ac[1] > 0.9 > ac[10]
  # 10 m stretches of GT: frames 0-13 (10.4 m, est. 13 m), 13-23 (11.6 m, est. 7 + 6 m), then
  # three exact ones; the trailing 4 m are dropped.
  drift = (np.log2(13 / 10.4) + np.log2(13 / 11.6)) / 5
  assert scale_errors.drift_with_gt_pairs(gt, est, np.zeros(40, bool)) == pytest.approx(drift)
  assert scale_errors.drift_with_gt_pairs(gt, est, d_gt < 1.2) == pytest.approx(0.0, abs=1e-12)
  # A stop is left out of the log2 errors.
  _, _, log2_stop = scale_errors.pair_log2_errors(_drive([0.8, 0.0, 0.8]), _drive([1.0, 0.1, 1.0]),
                                                  min_motion_m=0.5)
  assert np.isnan(log2_stop[1]) and np.isfinite(log2_stop[[0, 2]]).all()


def _write_run(root, name, gt, est):
  os.makedirs(os.path.join(root, name, "eval"))
  trajectory_io.write_kitti(os.path.join(root, name, "eval", "09_gt.txt"), gt)
  trajectory_io.write_kitti(os.path.join(root, name, "eval", "09.txt"), est)
  return os.path.join(root, name)


def test_cli_on_run_folders(tmp_path, capsys):
  gt = _drive(GT_STEPS)
  a = _write_run(tmp_path, "a", gt, _drive(EST_STEPS))
  b = _write_run(tmp_path, "b", gt, _drive(EST_STEPS * np.r_[np.ones(30), np.full(10, 1.1)]))
  assert scale_errors.main([a, b, "--sequences", "09"]) == 0
  out = capsys.readouterr().out
  assert "| 0.6-0.9 | 20 | +0.200 | 0 | - |" in out and "lag 1:" in out  # no turning pair
  assert "short (< 1.2 m) [20]: 0.000" in out
  assert f"correlation of its per-pair log2 errors with {a}'s:" in out
  other = _write_run(tmp_path, "c", _drive(GT_STEPS[:30]), _drive(EST_STEPS[:30]))
  with pytest.raises(ValueError, match="other frames"):
    scale_errors.main([a, other, "--sequences", "09"])
  with pytest.raises(FileNotFoundError, match=r"10\.txt"):
    scale_errors.main([a, "--sequences", "10"])
