"""Host metrics: vectorised `bevodom_jax.eval.metrics` vs the loop twin, hand-worked cases, evo."""

import math

import numpy as np
import pytest

from bevodom_jax.eval import metrics
from bevodom_jax.eval import plots
from bevodom_jax.reference import metrics as ref


def _rot(axis: str, angle: float) -> np.ndarray:
  c, s = math.cos(angle), math.sin(angle)
  if axis == "x":
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
  if axis == "y":
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _se3(rot: np.ndarray, trans) -> np.ndarray:
  out = np.eye(4)
  out[:3, :3] = rot
  out[:3, 3] = trans
  return out


def _random_rotation(rng) -> np.ndarray:
  q = rng.normal(size=4)
  q /= np.linalg.norm(q)
  w, x, y, z = q
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _random_walk(rng, n=420, step_m=2.2, planar=False):
  """Ego-style (z up) GT absolute poses of a car-like random walk, f64[n, 4, 4]."""
  poses = [np.eye(4)]
  yaw_rate = 0.0
  for _ in range(n - 1):
    yaw_rate = 0.9 * yaw_rate + rng.normal(scale=0.02)
    roll, pitch = (0.0, 0.0) if planar else rng.normal(scale=0.01, size=2)
    rot = _rot("z", yaw_rate) @ _rot("y", pitch) @ _rot("x", roll)
    forward = step_m * (1.0 + 0.2 * rng.uniform(-1, 1))
    dz = 0.0 if planar else rng.normal(scale=0.02)
    poses.append(poses[-1] @ _se3(rot, [forward, rng.normal(scale=0.02), dz]))
  return np.stack(poses)


def _noisy_estimate(rng, gt, scale=1.0, rot_sigma=0.003, trans_sigma=0.05):
  """Chain GT relative poses with per-step noise and an optional scale factor."""
  rel = metrics.relative_from_absolute(gt)
  noisy = []
  for r in rel:
    noise = _se3(_rot("z", rng.normal(scale=rot_sigma)) @ _rot("x", rng.normal(scale=rot_sigma)),
                 rng.normal(scale=trans_sigma, size=3))
    step = r @ noise
    step[:3, 3] *= scale
    noisy.append(step)
  return metrics.chain_relative(np.stack(noisy))


@pytest.fixture(scope="module")
def walk():
  rng = np.random.default_rng(7)
  gt = _random_walk(rng)
  est = _noisy_estimate(rng, gt, scale=1.03)
  return gt, est


# ---------------------------------------------------------------------------------------------
# Chaining.


def test_chain_relative_recovers_absolute_poses(walk):
  gt, _ = walk
  rel = metrics.relative_from_absolute(gt)
  chained = metrics.chain_relative(rel)
  assert chained.shape == gt.shape
  np.testing.assert_allclose(chained, gt, atol=1e-9)  # gt[0] = I
  np.testing.assert_allclose(ref.chain_relative(rel), chained, atol=1e-9)


def test_chain_relative_authors_matches_twin_and_differs_from_correct(walk):
  gt, _ = walk
  rel = metrics.relative_from_absolute(gt[:60])
  authors = metrics.chain_relative_authors(rel)
  np.testing.assert_allclose(authors, ref.chain_relative_authors(rel), atol=1e-12)
  np.testing.assert_allclose(metrics.chain_relative_authors(rel, include_identity=False),
                             authors[1:], atol=0)
  # The inverse-increment trajectory is not a rigid transform of the true one: its path goes
  # backwards (T_{k+1<-k} translates by about -step along x).
  assert authors[-1, 0, 3] < 0 < gt[59, 0, 3]


# ---------------------------------------------------------------------------------------------
# KITTI devkit.


@pytest.mark.parametrize("step", [10, 3])
def test_kitti_matches_devkit_twin(walk, step):
  gt, est = walk
  got = metrics.kitti_rte_rre(gt, est, step=step)
  want = ref.kitti_rte_rre(gt, est, step=step)
  assert got["num_segments"] == want["num_segments"] > 0
  np.testing.assert_allclose(got["rte_pct"], want["rte_pct"], rtol=1e-9)
  np.testing.assert_allclose(got["rre_deg_per_100m"], want["rre_deg_per_100m"], rtol=1e-7)
  # per-length means pool back to the overall mean
  counts = np.array([v["num_segments"] for v in got["per_length"].values()])
  rtes = np.array([v["rte_pct"] for v in got["per_length"].values()])
  ok = counts > 0
  np.testing.assert_allclose(np.sum(rtes[ok] * counts[ok]) / np.sum(counts), got["rte_pct"],
                             rtol=1e-12)


def test_kitti_perfect_estimate_is_zero(walk):
  gt, _ = walk
  got = metrics.kitti_rte_rre(gt, gt.copy())
  assert got["num_segments"] > 0
  assert got["rte_pct"] < 1e-10
  assert got["rre_deg_per_100m"] < 1e-4  # acos near 1 resolves ~1e-8 rad only (as the devkit)


def test_kitti_end_frame_is_strictly_greater():
  # Straight line, 1 m steps: dist is an exact integer, the end of a 100 m segment is 101 steps
  # away (dist == first + 100 is not "greater"), so a 100-frame-long line has no segment at all.
  line = np.stack([_se3(np.eye(3), [float(i), 0, 0]) for i in range(101)])
  assert metrics.kitti_rte_rre(line, line, lengths=(100.0,))["num_segments"] == 0
  assert math.isnan(metrics.kitti_rte_rre(line, line)["rte_pct"])
  longer = np.stack([_se3(np.eye(3), [float(i), 0, 0]) for i in range(102)])
  assert metrics.kitti_rte_rre(longer, longer, lengths=(100.0,))["num_segments"] == 1
  assert ref.kitti_rte_rre(longer, longer, lengths=(100.0,))["num_segments"] == 1


def test_scaled_estimate_rte_ten_percent_and_scale_drift_log2():
  n = 900
  gt = np.stack([_se3(np.eye(3), [float(i), 0, 0]) for i in range(n)])
  est = gt.copy()
  est[:, :3, 3] *= 1.1
  got = metrics.kitti_rte_rre(gt, est)
  # Error translation = 0.1 x the GT displacement (L + 1 m on this line) over L.
  want = np.mean([0.1 * (length + 1) / length for first in range(0, n, 10)
                  for length in metrics.KITTI_LENGTHS_M if first + length + 1 < n]) * 100
  np.testing.assert_allclose(got["rte_pct"], want, rtol=1e-10)
  assert 10.0 < got["rte_pct"] < 10.1
  assert got["rre_deg_per_100m"] < 1e-4
  drift = metrics.scale_drift(gt, est, segment_m=10.0)
  np.testing.assert_allclose(drift["scale_drift"], math.log2(1.1), rtol=1e-12)
  np.testing.assert_allclose(drift["scale_drift_per_step"], math.log2(1.1), rtol=1e-12)
  np.testing.assert_allclose(drift["segment_log2"], math.log2(1.1), rtol=1e-12)
  assert drift["num_scale_segments"] == (n - 1) // 10
  np.testing.assert_allclose(drift["segment_path_m"][:3], [5.0, 15.0, 25.0])


def test_constant_yaw_bias_rre_closed_form():
  # GT: straight line with 1 m steps; estimate: every step also yaws by delta. Planar rotations
  # commute, so a segment of n steps has a rotation error of exactly n * delta; n = L + 1 here.
  n, delta = 700, math.radians(0.05)
  gt = np.stack([_se3(np.eye(3), [float(i), 0, 0]) for i in range(n)])
  rel_gt = metrics.relative_from_absolute(gt)
  rel_est = np.stack([_se3(_rot("z", -delta), [0, 0, 0]) @ r for r in rel_gt])
  est = metrics.chain_relative(rel_est)
  got = metrics.kitti_rte_rre(gt, est)
  pairs = [(first, length) for first in range(0, n, 10) for length in metrics.KITTI_LENGTHS_M
           if first + length + 1 < n]
  want = np.mean([(length + 1) * delta / length for _, length in pairs]) * 18000 / math.pi
  assert got["num_segments"] == len(pairs)
  np.testing.assert_allclose(got["rre_deg_per_100m"], want, rtol=1e-8)
  np.testing.assert_allclose(est[-1, :3, :3], _rot("z", (n - 1) * delta), atol=1e-9)
  want_ref = ref.kitti_rte_rre(gt, est)
  np.testing.assert_allclose(got["rte_pct"], want_ref["rte_pct"], rtol=1e-9)
  assert got["rte_pct"] > 1.0  # the arc drifts sideways


def test_invariance_rotation_conjugation_and_world_change(walk):
  gt, est = walk
  rng = np.random.default_rng(3)
  conj = _se3(_random_rotation(rng), [0, 0, 0])
  world = _se3(_random_rotation(rng), rng.normal(scale=50, size=3))
  base = metrics.kitti_rte_rre(gt, est)
  base_drift = metrics.scale_drift(gt, est)
  base_ate = metrics.ate(gt[:, :3, 3], est[:, :3, 3], with_scale=False)
  for g, e in [(conj @ gt @ conj.T, conj @ est @ conj.T), (world @ gt, world @ est)]:
    got = metrics.kitti_rte_rre(g, e)
    assert got["num_segments"] == base["num_segments"]
    np.testing.assert_allclose(got["rte_pct"], base["rte_pct"], rtol=1e-9)
    np.testing.assert_allclose(got["rre_deg_per_100m"], base["rre_deg_per_100m"], rtol=1e-6)
    np.testing.assert_allclose(metrics.scale_drift(g, e)["scale_drift"],
                               base_drift["scale_drift"], rtol=1e-9)
    np.testing.assert_allclose(metrics.ate(g[:, :3, 3], e[:, :3, 3], with_scale=False)["rmse"],
                               base_ate["rmse"], rtol=1e-7)
  # A conjugation that moves the body origin (here 1 m) does change RTE.
  shift = _se3(np.eye(3), [0.0, 1.0, 0.0])
  moved = metrics.kitti_rte_rre(shift @ gt @ np.linalg.inv(shift),
                                shift @ est @ np.linalg.inv(shift))
  assert abs(moved["rte_pct"] - base["rte_pct"]) > 1e-3 * base["rte_pct"]


# ---------------------------------------------------------------------------------------------
# ATE / alignment.


def test_alignment_recovers_similarity_and_matches_umeyama_twin():
  rng = np.random.default_rng(11)
  x = rng.normal(scale=10.0, size=(60, 3))
  rot, trans, scale = _random_rotation(rng), rng.normal(size=3), 0.7
  y = scale * x @ rot.T + trans
  r, t, s = metrics.align_points(x, y, with_scale=True)
  np.testing.assert_allclose(r, rot, atol=1e-9)
  np.testing.assert_allclose(t, trans, atol=1e-8)
  np.testing.assert_allclose(s, scale, rtol=1e-10)
  r2, t2, s2 = ref.umeyama(x, y, with_scale=True)
  np.testing.assert_allclose(r2, rot, atol=1e-9)
  np.testing.assert_allclose(s2, scale, rtol=1e-10)
  # With noise both reach the same optimum.
  y_noisy = y + rng.normal(scale=0.5, size=y.shape)
  for with_scale in (False, True):
    got = metrics.ate(y_noisy, x, with_scale=with_scale)
    want = ref.ate(y_noisy, x, with_scale=with_scale)
    for key in ("mean", "rmse", "scale"):
      np.testing.assert_allclose(got[key], want[key], rtol=1e-9)


def test_alignment_never_reflects():
  rng = np.random.default_rng(5)
  x = rng.normal(size=(40, 3))
  y = x * np.array([1.0, 1.0, -1.0])  # a mirror image: the best orthogonal map is a reflection
  r, _, _ = metrics.align_points(x, y, with_scale=False)
  np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
  np.testing.assert_allclose(metrics.ate(y, x, with_scale=False)["rmse"],
                             ref.ate(y, x, with_scale=False)["rmse"], rtol=1e-9)


def test_sim3_ate_of_scaled_trajectory_is_zero(walk):
  gt, _ = walk
  rng = np.random.default_rng(2)
  sim = _se3(_random_rotation(rng), rng.normal(scale=20, size=3))
  est_xyz = 0.6 * gt[:, :3, 3] @ sim[:3, :3].T + sim[:3, 3]
  got = metrics.ate(gt[:, :3, 3], est_xyz, with_scale=True)
  assert got["rmse"] < 1e-8
  np.testing.assert_allclose(got["scale"], 1 / 0.6, rtol=1e-10)
  assert metrics.ate(gt[:, :3, 3], est_xyz, with_scale=False)["rmse"] > 10.0


def test_ate_matches_evo_ape(walk):
  pytest.importorskip("evo")
  from evo import main_ape
  from evo.core import metrics as evo_metrics
  from evo.core import trajectory
  gt, est = walk
  for with_scale in (False, True):
    ref_traj = trajectory.PosePath3D(poses_se3=list(gt))
    est_traj = trajectory.PosePath3D(poses_se3=list(est))
    result = main_ape.ape(ref_traj, est_traj, evo_metrics.PoseRelation.translation_part,
                          align=True, correct_scale=with_scale)
    ours = metrics.ate(gt[:, :3, 3], est[:, :3, 3], with_scale=with_scale)
    np.testing.assert_allclose(ours["rmse"], result.stats["rmse"], rtol=1e-7)
    np.testing.assert_allclose(ours["mean"], result.stats["mean"], rtol=1e-7)
    assert ours["rmse"] > 0.5  # a real, non-trivial error


# ---------------------------------------------------------------------------------------------
# Scale drift, planar projection, full report.


def test_scale_drift_matches_twin(walk):
  gt, est = walk
  for segment_m in (10.0, 37.5):
    got = metrics.scale_drift(gt, est, segment_m=segment_m)
    want = ref.scale_drift(gt, est, segment_m=segment_m)
    assert got["num_scale_segments"] == want["num_scale_segments"] > 10
    np.testing.assert_allclose(got["scale_drift"], want["scale_drift"], rtol=1e-10)
    np.testing.assert_allclose(got["scale_drift_per_step"], want["scale_drift_per_step"],
                               rtol=1e-10)
    np.testing.assert_allclose(got["segment_log2"], want["segment_log2"], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(got["segment_path_m"], want["segment_path_m"], rtol=1e-12)
    np.testing.assert_allclose(got["segment_turn_deg"], want["segment_turn_deg"], atol=1e-6)
    assert got["num_straight_segments"] == want["num_straight_segments"]
    for key in ("scale_drift_straight", "scale_drift_turning"):
      np.testing.assert_allclose(got[key], want[key], rtol=1e-10)
  # The estimate is 3 % long: log2(1.03) = 0.0426 on average, blurred by the noise.
  drift = metrics.scale_drift(gt, est)
  assert 0.02 < np.mean(drift["segment_log2"]) < 0.07


def test_scale_drift_splits_straight_and_turning_segments():
  # 20 m straight ahead, then a 90 deg left arc of radius 20 m (31.4 m) in 1 m steps; the
  # estimate is twice as long on the straight and exact on the arc.
  poses, est = [], []
  for k in range(21):
    poses.append(_se3(np.eye(3), [float(k), 0.0, 0.0]))
    est.append(_se3(np.eye(3), [2.0 * k, 0.0, 0.0]))
  for k in range(1, 32):
    a = k / 20.0
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    offset = [20.0 * np.sin(a), 20.0 * (1.0 - np.cos(a)), 0.0]
    poses.append(_se3(rot, [20.0 + offset[0], offset[1], 0.0]))
    est.append(_se3(rot, [40.0 + offset[0], offset[1], 0.0]))
  got = metrics.scale_drift(np.stack(poses), np.stack(est), segment_m=10.0)
  # Segments [0, 10] and [10, 20] are straight (log2 2 = 1 each); the rest lie on the arc (its
  # 1 m steps are chords of 2 R sin(1 / 40), so 11 steps make 10 m), turning (end - start) / 20
  # rad each, estimated exactly.
  bounds = got["segment_bounds"]
  np.testing.assert_array_equal(bounds[:2], [[0, 10], [10, 20]])
  assert len(bounds) == 4 and np.all(bounds[2:, 0] >= 20)
  np.testing.assert_allclose(got["segment_turn_deg"],
                             np.degrees(np.maximum(bounds[:, 1] - np.maximum(bounds[:, 0], 20),
                                                   0) / 20.0), atol=1e-6)
  assert got["num_straight_segments"] == 2
  np.testing.assert_allclose(got["scale_drift_straight"], 1.0, rtol=1e-12)
  np.testing.assert_allclose(got["scale_drift_turning"], 0.0, atol=1e-12)
  np.testing.assert_allclose(got["scale_drift"], 0.5, rtol=1e-12)


def test_scale_drift_skips_stationary_steps():
  xs = [0.0, 1.0, 1.0, 1.0, 2.0, 3.0]  # two stationary steps
  gt = np.stack([_se3(np.eye(3), [x, 0, 0]) for x in xs])
  est = np.stack([_se3(np.eye(3), [2 * x, 0, 0]) for x in xs])
  est[2, 0, 3] += 0.3  # motion while GT stands still must not count
  got = metrics.scale_drift(gt, est, segment_m=1.0)
  assert got["num_scale_steps"] == 3
  np.testing.assert_allclose(got["scale_drift_per_step"], 1.0, rtol=1e-12)  # log2(2)
  # A U-turn: the first 10 m segment returns to its start (no displacement) and is skipped.
  xs = [0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0] + list(range(1, 12))
  gt = np.stack([_se3(np.eye(3), [float(x), 0, 0]) for x in xs])
  est = gt.copy()
  est[:, :3, 3] *= 2.0
  got = metrics.scale_drift(gt, est, segment_m=10.0)
  assert got["num_scale_segments"] == 1
  np.testing.assert_array_equal(got["segment_bounds"], [[10, 20]])
  np.testing.assert_allclose(got["scale_drift"], 1.0, rtol=1e-12)
  assert ref.scale_drift(gt, est, segment_m=10.0)["num_scale_segments"] == 1


def test_planar_3dof_keeps_yaw_xy():
  rng = np.random.default_rng(4)
  poses = []
  for _ in range(20):
    yaw, pitch, roll = rng.uniform(-3, 3), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
    poses.append((_se3(_rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll), rng.normal(size=3)),
                  yaw))
  mats = np.stack([p for p, _ in poses])
  got = metrics.planar_3dof(mats)
  for (p, yaw), g in zip(poses, got):
    np.testing.assert_allclose(g[:3, :3], _rot("z", yaw), atol=1e-12)
    np.testing.assert_allclose(g[:3, 3], [p[0, 3], p[1, 3], 0.0], atol=0)
  np.testing.assert_allclose(ref.planar_3dof(mats), got, atol=1e-12)


def test_evaluate_trajectory_keys_and_frames(walk):
  gt, est = walk
  out = metrics.evaluate_trajectory(gt, est, 10.0)
  keys = {"rte_pct", "rre_deg_per_100m", "ate_se3_mean_m", "ate_se3_rmse_m", "ate_sim3_mean_m",
          "ate_sim3_rmse_m", "scale_drift", "scale_drift_per_step", "scale_segment_m",
          "num_segments"}
  for dof in ("3dof", "6dof"):
    assert keys <= set(out[dof])
    assert all(np.isfinite(out[dof][k]) for k in keys)
  assert out["6dof"]["rte_pct"] == metrics.kitti_rte_rre(gt, est)["rte_pct"]
  # 3-DoF drops roll/pitch/z noise: a different, here lower, rotation drift.
  assert out["3dof"]["rre_deg_per_100m"] != out["6dof"]["rre_deg_per_100m"]
  # Camera-axis input gives the same numbers once conjugated back.
  c = np.eye(4)
  c[:3, :3] = metrics._CAM_TO_EGO_ROT
  cam = metrics.evaluate_trajectory(c.T @ gt @ c, c.T @ est @ c, 10.0, pose_frame="cam")
  for dof in ("3dof", "6dof"):
    for k in keys:
      np.testing.assert_allclose(cam[dof][k], out[dof][k], rtol=1e-6, atol=1e-9)
  with pytest.raises(ValueError, match="pose_frame"):
    metrics.evaluate_trajectory(gt, est, pose_frame="world")


def test_bad_input_is_rejected(walk):
  gt, est = walk
  with pytest.raises(ValueError, match="same number"):
    metrics.kitti_rte_rre(gt, est[:-1])
  with pytest.raises(ValueError, match=r"f64\[N, 4, 4\]"):
    metrics.kitti_rte_rre(gt[:, :3], est[:, :3])
  bad = est.copy()
  bad[3, 0, 3] = np.nan
  with pytest.raises(ValueError, match="NaN"):
    metrics.scale_drift(gt, bad)


def test_plots_write_png(tmp_path, walk):
  gt, est = walk
  path = tmp_path / "traj.png"
  plots.plot_trajectories(path, {"noisy": est[:, :2, 3]}, gt[:, :2, 3], title="walk")
  drift = metrics.scale_drift(gt, est)
  path2 = tmp_path / "sub" / "scale.png"
  plots.plot_scale_drift(path2, {"noisy": (drift["segment_path_m"], drift["segment_log2"])},
                         title="scale")
  for p in (path, path2):
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert sorted(f.name for f in tmp_path.iterdir()) == ["sub", "traj.png"]  # no temp left over
  with pytest.raises(ValueError, match="noisy"):
    plots.plot_trajectories(path, {"noisy": est[:, :3, 3]}, gt[:, :2, 3])


def test_pair_errors_by_hand():
  from bevodom_jax.eval import evaluation
  gt = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.1], [0.05, 0.0, 0.0]])
  pred = np.array([[2.0, 0.0, 0.0], [1.0, 0.0, 0.1 + np.radians(2.0)], [0.5, 0.0, 0.0]])
  got = evaluation.pair_errors(pred, gt)
  assert got["trans_err_m"] == pytest.approx((1.0 + 1.0 + 0.45) / 3)
  assert got["yaw_err_deg"] == pytest.approx(2.0 / 3)
  # |log2(2 / 1)| = 1 and |log2(1 / 2)| = 1; the third pair (5 cm of GT motion) is left out.
  assert got["log2_scale_err"] == pytest.approx(1.0)
  assert got["pairs"] == 3
  wrapped = evaluation.pair_errors(np.array([[1.0, 0, np.pi - 0.01]]), np.array([[1.0, 0, -np.pi + 0.01]]))
  assert wrapped["yaw_err_deg"] == pytest.approx(np.degrees(0.02))
  with pytest.raises(ValueError, match="pair_errors"):
    evaluation.pair_errors(np.zeros((2, 3)), np.zeros((3, 3)))
