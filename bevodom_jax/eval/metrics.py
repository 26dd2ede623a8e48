"""Host-side odometry metrics (NumPy, float64): chaining, KITTI devkit RTE/RRE, ATE, scale drift.

All poses are `f64[N, 4, 4]` rigid transforms (last row 0 0 0 1) in one consistent frame
convention for GT and estimate; relative poses are `T_{k+1<-k} = inv(P_{k+1}) @ P_k` (DESIGN.md).

Frame invariance (tested): every metric here is unchanged when both trajectories are conjugated by
the same rotation, `P -> A P A^-1` with A a pure rotation (e.g. camera-0 axes <-> ego axes), and
when both are left-multiplied by any rigid transform (a different world origin). It is NOT
invariant under a conjugation with a translation (e.g. cam0 vs cam2 optical centre, 6 cm), which
moves the body origin: numbers in the cam0 and the cam2/ego origin differ slightly.

The twin `bevodom_jax.reference.metrics` computes the same quantities with loops.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bevodom_jax import poses as poses_lib

KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)

# Steps whose GT translation is shorter than this are skipped by the per-step scale drift (a
# stationary car has no defined scale ratio).
MIN_STEP_M = 0.01
# Estimated displacements are floored here before the log (a zero estimate gives a large but
# finite drift instead of inf).
_MIN_DISPLACEMENT_M = 1e-9
# A scale-drift segment whose GT orientation turns by less than this between its first and last
# frame counts as straight (`scale_drift_straight`), else as turning (`scale_drift_turning`).
STRAIGHT_TURN_DEG = 2.0

# Ego axes from camera axes (DESIGN.md `cam_to_ego` rotation), f64[3, 3] read-only; kept for
# callers and tests (`cam_axes_to_ego_axes` uses `poses.CAM_TO_EGO`).
_CAM_TO_EGO_ROT = poses_lib.CAM_TO_EGO[:3, :3]


def _check_pair(gt: Any, est: Any) -> tuple[np.ndarray, np.ndarray]:
  gt = poses_lib.as_trajectory(gt, "gt")
  est = poses_lib.as_trajectory(est, "est")
  if gt.shape != est.shape:
    raise ValueError(f"gt and est must have the same number of poses, got {gt.shape[0]} and "
                     f"{est.shape[0]}")
  return gt, est


# ---------------------------------------------------------------------------------------------
# Chaining.


def chain_relative(rel: Any) -> np.ndarray:
  """Absolute poses from relative ones, identity first.

  Args:
    rel: f64[M, 4, 4], `rel[k] = T_{k+1<-k}` (maps points of frame k into frame k+1).
  Returns:
    f64[M+1, 4, 4] with `P_0 = I` and `P_{k+1} = P_k @ inv(T_{k+1<-k})` (docs/reference.md §7, the
    geometrically
    correct order).
  """
  # General inverse: tolerates slightly non-orthonormal inputs.
  return poses_lib.chain_relative(poses_lib.as_trajectory(rel, "rel"))


def chain_relative_authors(rel: Any, *, include_identity: bool = True) -> np.ndarray:
  """The authors' chaining quirk, `T_cum <- T_cum @ T_{k+1<-k}` (docs/reference.md §7), for
  comparison only.

  This is the trajectory of the inverse increments, not a rigid transform of the true one. The
  authors write N poses for N pairs (no identity first); `include_identity=True` prepends I so
  that the result lines up frame by frame with `chain_relative`.

  Args:
    rel: f64[M, 4, 4] relative poses `T_{k+1<-k}`.
  Returns:
    f64[M+1, 4, 4] (or f64[M, 4, 4] without the identity).
  """
  rel = poses_lib.as_trajectory(rel, "rel")
  poses = [np.eye(4)]
  for k in range(rel.shape[0]):
    poses.append(poses[-1] @ rel[k])
  out = np.stack(poses)
  return out if include_identity else out[1:]


def relative_from_absolute(poses: Any) -> np.ndarray:
  """`f64[N, 4, 4]` absolute -> `f64[N-1, 4, 4]` relative `T_{k+1<-k} = inv(P_{k+1}) P_k`."""
  return poses_lib.relative_from_absolute(poses_lib.as_trajectory(poses, "poses"))


# ---------------------------------------------------------------------------------------------
# KITTI devkit RTE / RRE.


def trajectory_distances(poses: Any) -> np.ndarray:
  """Cumulative path length `f64[N]` (devkit `trajectoryDistances`), 0 at the first pose."""
  poses = poses_lib.as_trajectory(poses, "poses")
  steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
  return np.concatenate([[0.0], np.cumsum(steps)])


def _rotation_angle(rot: np.ndarray) -> np.ndarray:
  """Angle of `f64[..., 3, 3]` rotations as the devkit: acos(clip((trace - 1) / 2, -1, 1))."""
  cos = 0.5 * (np.trace(rot, axis1=-2, axis2=-1) - 1.0)
  return np.arccos(np.clip(cos, -1.0, 1.0))


def kitti_rte_rre(gt: Any, est: Any, *, step: int = 10,
                  lengths: tuple[float, ...] = KITTI_LENGTHS_M) -> dict[str, Any]:
  """KITTI odometry devkit translation / rotation drift (`calcSequenceErrors`), float64.

  First frames every `step` poses; for each length L the end frame is the first frame whose GT
  path distance is strictly greater than `dist[first] + L` (segments that run past the end are
  dropped); error = inv(inv(est_f) est_l) @ (inv(gt_f) gt_l); t_err = |e_t| / L,
  r_err = angle(e_R) / L; pooled mean over every (first, L) pair. RTE is reported in % (x100) and
  RRE in deg per 100 m (x100 x 180/pi), as the authors (docs/reference.md §7) -- a mean, not an
  RMSE.

  Args:
    gt, est: f64[N, 4, 4] absolute poses.
  Returns:
    dict(rte_pct, rre_deg_per_100m, num_segments, per_length={L: dict(rte_pct,
    rre_deg_per_100m, num_segments)}). With no segment (trajectory shorter than min(lengths))
    the errors are NaN and num_segments 0 (the authors return 10000).
  """
  gt, est = _check_pair(gt, est)
  if step < 1:
    raise ValueError(f"step must be >= 1, got {step}")
  dist = trajectory_distances(gt)
  n = gt.shape[0]
  firsts_all = np.arange(0, n, step)
  t_all, r_all = [], []
  per_length = {}
  for length in lengths:
    lasts = np.searchsorted(dist, dist[firsts_all] + length, side="right")  # first dist > d + L
    valid = lasts < n
    firsts, lasts = firsts_all[valid], lasts[valid]
    delta_gt = poses_lib.se3_inverse(gt[firsts]) @ gt[lasts]
    delta_est = poses_lib.se3_inverse(est[firsts]) @ est[lasts]
    err = np.linalg.inv(delta_est) @ delta_gt
    t_err = np.linalg.norm(err[:, :3, 3], axis=1) / length
    r_err = _rotation_angle(err[:, :3, :3]) / length
    t_all.append(t_err)
    r_all.append(r_err)
    per_length[float(length)] = _drift_stats(t_err, r_err)
  out = _drift_stats(np.concatenate(t_all), np.concatenate(r_all))
  out["per_length"] = per_length
  return out


def _drift_stats(t_err: np.ndarray, r_err: np.ndarray) -> dict[str, Any]:
  if t_err.size == 0:
    return {"rte_pct": float("nan"), "rre_deg_per_100m": float("nan"), "num_segments": 0}
  return {"rte_pct": float(np.mean(t_err) * 100.0),
          "rre_deg_per_100m": float(np.mean(r_err) * 100.0 * 180.0 / np.pi),
          "num_segments": int(t_err.size)}


# ---------------------------------------------------------------------------------------------
# ATE with Umeyama alignment.


def align_points(source: Any, target: Any, *, with_scale: bool) -> tuple[np.ndarray, np.ndarray,
                                                                         float]:
  """Least-squares similarity `target ~ s R source + t` (the Umeyama 1991 optimum).

  The rotation comes from Horn's (1987) closed-form quaternion solution (top eigenvector of a
  4x4 symmetric matrix), which reaches the same optimum as Umeyama's SVD (a proper rotation,
  never a reflection); the twin in `reference/metrics.py` uses the SVD so the two are independent.
  The scale is the least-squares scale for that rotation, sum(y' . R x') / sum(|x'|^2), equal to
  Umeyama's trace(D S) / sigma_x^2.

  Args:
    source: f64[N, 3] points to move (the estimate); target: f64[N, 3] (the GT).
  Returns:
    (R f64[3, 3], t f64[3], s) with s = 1 when `with_scale` is False.
  """
  x = np.asarray(source, dtype=np.float64)
  y = np.asarray(target, dtype=np.float64)
  if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
    raise ValueError(f"expected two f64[N, 3] point sets, got {x.shape} and {y.shape}")
  if x.shape[0] < 2:
    raise ValueError(f"alignment needs at least 2 points, got {x.shape[0]}")
  mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
  xc, yc = x - mean_x, y - mean_y
  m = xc.T @ yc  # [3, 3], m[a, b] = sum_i x_a y_b
  sxx, sxy, sxz = m[0]
  syx, syy, syz = m[1]
  szx, szy, szz = m[2]
  horn = np.array([
      [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
      [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
      [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
      [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz]])
  _, vecs = np.linalg.eigh(horn)
  qw, qx, qy, qz = vecs[:, -1]  # unit quaternion of the largest eigenvalue
  rot = np.array([
      [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
      [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
      [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)]])
  scale = 1.0
  if with_scale:
    var_x = float(np.sum(xc * xc))
    if var_x <= 0.0:
      raise ValueError("Sim(3) alignment of a trajectory whose positions are all equal")
    scale = float(np.sum(yc * (xc @ rot.T)) / var_x)
  trans = mean_y - scale * rot @ mean_x
  return rot, trans, scale


def ate(gt_xyz: Any, est_xyz: Any, *, with_scale: bool) -> dict[str, float]:
  """Absolute trajectory error of positions after SE(3) (or Sim(3)) alignment of est onto gt.

  Args:
    gt_xyz, est_xyz: f64[N, 3] positions of matching frames.
  Returns:
    dict(mean, rmse, scale): mean / RMSE of |gt_i - (s R est_i + t)| in metres; scale = s.
  """
  gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
  est_xyz = np.asarray(est_xyz, dtype=np.float64)
  rot, trans, scale = align_points(est_xyz, gt_xyz, with_scale=with_scale)
  aligned = scale * est_xyz @ rot.T + trans
  err = np.linalg.norm(gt_xyz - aligned, axis=1)
  return {"mean": float(np.mean(err)), "rmse": float(np.sqrt(np.mean(err * err))),
          "scale": scale}


# ---------------------------------------------------------------------------------------------
# Scale drift (paper eq. 5).


def scale_segments(gt: Any, *, segment_m: float) -> np.ndarray:
  """Consecutive, non-overlapping GT path stretches of `segment_m` metres.

  Segment j starts where segment j-1 ended (the first at frame 0) and ends at the first frame
  whose GT path distance is >= start distance + segment_m; the trailing partial stretch is dropped.

  Returns:
    i64[S, 2] (start frame, end frame) pairs.
  """
  if segment_m <= 0:
    raise ValueError(f"segment_m must be > 0, got {segment_m}")
  dist = trajectory_distances(gt)
  bounds = []
  start = 0
  while True:
    end = int(np.searchsorted(dist, dist[start] + segment_m, side="left"))  # first >= target
    if end >= dist.shape[0]:
      break
    bounds.append((start, end))
    start = end
  return np.asarray(bounds, dtype=np.int64).reshape(-1, 2)


def scale_drift(gt: Any, est: Any, *, segment_m: float = 10.0) -> dict[str, Any]:
  """Scale drift D = mean_i |log2(d_i / d_i^GT)| (paper eq. 5) and its per-step variant.

  Segments: `scale_segments(gt, segment_m)`; d_i (d_i^GT) is the straight-line displacement of
  the estimate (GT) between the segment's first and last frame. A displacement length is
  unchanged by any rigid alignment of the estimate, so no alignment is needed (the SE(3)-aligned
  numbers of the paper are the same). Segments whose GT displacement is < MIN_STEP_M (a U-turn on
  the spot) are skipped. Per-step variant: |log2(|t_est_k| / |t_gt_k|)| over the relative steps
  k whose GT translation is >= MIN_STEP_M.

  Args:
    gt, est: f64[N, 4, 4] absolute poses.
  Returns:
    dict(scale_drift, scale_drift_per_step, num_scale_segments, num_scale_steps,
    scale_drift_straight / scale_drift_turning (the same mean over the segments whose GT
    rotation angle between first and last frame is below / at least STRAIGHT_TURN_DEG),
    num_straight_segments, segment_bounds i64[S, 2], segment_path_m f64[S] (GT path distance of
    each segment's middle, for plots), segment_log2 f64[S] (signed log2(d / d^GT)),
    segment_turn_deg f64[S], step_log2 f64[K]). Without segments (or steps) a drift is NaN.
  """
  gt, est = _check_pair(gt, est)
  dist = trajectory_distances(gt)
  bounds = scale_segments(gt, segment_m=segment_m)
  first, last = bounds[:, 0], bounds[:, 1]
  d_gt = np.linalg.norm(gt[last, :3, 3] - gt[first, :3, 3], axis=1)
  d_est = np.linalg.norm(est[last, :3, 3] - est[first, :3, 3], axis=1)
  keep = d_gt >= MIN_STEP_M
  bounds, d_gt, d_est = bounds[keep], d_gt[keep], d_est[keep]
  seg_log2 = np.log2(np.maximum(d_est, _MIN_DISPLACEMENT_M) / d_gt)
  seg_path = 0.5 * (dist[bounds[:, 0]] + dist[bounds[:, 1]])
  turn = np.einsum("sji,sjk->sik", gt[bounds[:, 0], :3, :3], gt[bounds[:, 1], :3, :3])
  seg_turn = np.degrees(np.arccos(np.clip((np.trace(turn, axis1=1, axis2=2) - 1.0) / 2.0,
                                          -1.0, 1.0)))
  straight = seg_turn < STRAIGHT_TURN_DEG

  step_gt = np.linalg.norm(relative_from_absolute(gt)[:, :3, 3], axis=1)
  step_est = np.linalg.norm(relative_from_absolute(est)[:, :3, 3], axis=1)
  moving = step_gt >= MIN_STEP_M
  step_log2 = np.log2(np.maximum(step_est[moving], _MIN_DISPLACEMENT_M) / step_gt[moving])

  def _mean_abs(v: np.ndarray) -> float:
    return float(np.mean(np.abs(v))) if v.size else float("nan")

  return {"scale_drift": _mean_abs(seg_log2), "scale_drift_per_step": _mean_abs(step_log2),
          "num_scale_segments": int(seg_log2.size), "num_scale_steps": int(step_log2.size),
          "scale_drift_straight": _mean_abs(seg_log2[straight]),
          "scale_drift_turning": _mean_abs(seg_log2[~straight]),
          "num_straight_segments": int(np.sum(straight)),
          "segment_bounds": bounds, "segment_path_m": seg_path, "segment_log2": seg_log2,
          "segment_turn_deg": seg_turn, "step_log2": step_log2}


# ---------------------------------------------------------------------------------------------
# 3-DoF projection and the full report.


def planar_3dof(poses: Any) -> np.ndarray:
  """Project poses to the ground plane: keep x, y and the ZYX-Euler yaw; roll, pitch, z = 0.

  The poses must be in a z-up convention (ego axes, DESIGN.md); this is the authors' 3-DoF GT
  (docs/reference.md §1.2).

  Args:
    poses: f64[N, 4, 4].
  Returns:
    f64[N, 4, 4] planar poses.
  """
  # ZYX Euler: R = Rz(yaw) Ry(pitch) Rx(roll); yaw = atan2(R10, R00).
  return poses_lib.planar_se3(poses_lib.as_trajectory(poses, "poses"))


def cam_axes_to_ego_axes(poses: Any) -> np.ndarray:
  """Conjugate camera-convention poses by the camera->ego axis rotation, `C P C^-1`."""
  return poses_lib.cam_to_ego_frame(poses_lib.as_trajectory(poses, "poses"), poses_lib.CAM_TO_EGO)


def _metrics_block(gt: np.ndarray, est: np.ndarray, segment_m: float) -> dict[str, Any]:
  drift = kitti_rte_rre(gt, est)
  ate_se3 = ate(gt[:, :3, 3], est[:, :3, 3], with_scale=False)
  ate_sim3 = ate(gt[:, :3, 3], est[:, :3, 3], with_scale=True)
  scale = scale_drift(gt, est, segment_m=segment_m)
  return {
      "rte_pct": drift["rte_pct"],
      "rre_deg_per_100m": drift["rre_deg_per_100m"],
      "num_segments": drift["num_segments"],
      "per_length": {str(int(k)) if float(k).is_integer() else str(k): v
                     for k, v in drift["per_length"].items()},
      "ate_se3_mean_m": ate_se3["mean"],
      "ate_se3_rmse_m": ate_se3["rmse"],
      "ate_sim3_mean_m": ate_sim3["mean"],
      "ate_sim3_rmse_m": ate_sim3["rmse"],
      "ate_sim3_scale": ate_sim3["scale"],
      "scale_drift": scale["scale_drift"],
      "scale_drift_per_step": scale["scale_drift_per_step"],
      "scale_drift_straight": scale["scale_drift_straight"],
      "scale_drift_turning": scale["scale_drift_turning"],
      "scale_segment_m": float(segment_m),
      "num_scale_segments": scale["num_scale_segments"],
      "num_straight_segments": scale["num_straight_segments"],
      "num_frames": int(gt.shape[0]),
      "gt_path_length_m": float(trajectory_distances(gt)[-1]),
  }


def evaluate_trajectory(gt: Any, est: Any, segment_m: float = 10.0, *,
                        pose_frame: str = "ego") -> dict[str, dict[str, Any]]:
  """Every metric on the full 6-DoF poses and on their 3-DoF ground-plane projections.

  Args:
    gt, est: f64[N, 4, 4] absolute poses of the same frames, in one convention.
    segment_m: scale drift segment length (EvalConfig.scale_segment_m).
    pose_frame: "ego" (x forward, y left, z up) or "cam" (KITTI camera axes: x right, y down,
      z forward). Camera poses are conjugated to ego axes before the 3-DoF projection; the 6-DoF
      numbers are the same either way (rotation conjugation invariance).
  Returns:
    {"3dof": {...}, "6dof": {...}}, each with rte_pct, rre_deg_per_100m, num_segments,
    per_length, ate_se3_mean_m, ate_se3_rmse_m, ate_sim3_mean_m, ate_sim3_rmse_m, ate_sim3_scale,
    scale_drift, scale_drift_per_step, scale_drift_straight, scale_drift_turning,
    scale_segment_m, num_scale_segments, num_straight_segments, num_frames, gt_path_length_m
    (plain Python numbers; NaN where undefined).
  """
  gt, est = _check_pair(gt, est)
  if pose_frame == "cam":
    gt, est = cam_axes_to_ego_axes(gt), cam_axes_to_ego_axes(est)
  elif pose_frame != "ego":
    raise ValueError(f"pose_frame must be 'ego' or 'cam', got {pose_frame!r}")
  return {"3dof": _metrics_block(planar_3dof(gt), planar_3dof(est), segment_m),
          "6dof": _metrics_block(gt, est, segment_m)}
