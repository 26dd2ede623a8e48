"""Loop twin of `bevodom_jax.eval.metrics`, written independently for parity tests.

The KITTI part follows the C++ devkit (`evaluate_odometry.cpp`: trajectoryDistances,
lastFrameFromSegmentLength, rotationError, translationError, calcSequenceErrors) line by line;
the alignment is Umeyama (1991) with the SVD, from the paper's formulas; scale drift by loops.
Nothing here is imported from the vectorised module.
"""

from __future__ import annotations

import math

import numpy as np


def chain_relative(rel):
  """P_k = inv(T_{k<-0}) with T_{k<-0} = rel[k-1] @ ... @ rel[0]; P_0 = I.  f64[M+1, 4, 4]."""
  rel = np.asarray(rel, dtype=np.float64)
  out = [np.eye(4)]
  t_k_from_0 = np.eye(4)
  for k in range(rel.shape[0]):
    t_k_from_0 = rel[k] @ t_k_from_0
    out.append(np.linalg.inv(t_k_from_0))
  return np.stack(out)


def chain_relative_authors(rel):
  """T_cum <- T_cum @ rel[k] (the authors' order), identity first.  f64[M+1, 4, 4]."""
  rel = np.asarray(rel, dtype=np.float64)
  out = [np.eye(4)]
  for k in range(rel.shape[0]):
    out.append(np.dot(out[k], rel[k]))
  return np.stack(out)


def trajectory_distances(poses):
  dist = [0.0]
  for i in range(1, len(poses)):
    dx = poses[i][0, 3] - poses[i - 1][0, 3]
    dy = poses[i][1, 3] - poses[i - 1][1, 3]
    dz = poses[i][2, 3] - poses[i - 1][2, 3]
    dist.append(dist[i - 1] + math.sqrt(dx * dx + dy * dy + dz * dz))
  return dist


def last_frame_from_segment_length(dist, first_frame, length):
  for i in range(first_frame, len(dist)):
    if dist[i] > dist[first_frame] + length:
      return i
  return -1


def rotation_error(pose_error):
  a = pose_error[0, 0]
  b = pose_error[1, 1]
  c = pose_error[2, 2]
  d = 0.5 * (a + b + c - 1.0)
  return math.acos(max(min(d, 1.0), -1.0))


def translation_error(pose_error):
  dx, dy, dz = pose_error[0, 3], pose_error[1, 3], pose_error[2, 3]
  return math.sqrt(dx * dx + dy * dy + dz * dz)


def calc_sequence_errors(poses_gt, poses_result, step_size=10,
                         lengths=(100, 200, 300, 400, 500, 600, 700, 800)):
  """List of (first_frame, r_err per m, t_err per m, length) as the C++ devkit."""
  err = []
  dist = trajectory_distances(poses_gt)
  for first_frame in range(0, len(poses_gt), step_size):
    for length in lengths:
      last_frame = last_frame_from_segment_length(dist, first_frame, length)
      if last_frame == -1:
        continue
      pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
      pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
      pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
      r_err = rotation_error(pose_error)
      t_err = translation_error(pose_error)
      err.append((first_frame, r_err / length, t_err / length, length))
  return err


def kitti_rte_rre(gt, est, step=10, lengths=(100, 200, 300, 400, 500, 600, 700, 800)):
  gt = np.asarray(gt, dtype=np.float64)
  est = np.asarray(est, dtype=np.float64)
  err = calc_sequence_errors(gt, est, step, lengths)
  if not err:
    return {"rte_pct": float("nan"), "rre_deg_per_100m": float("nan"), "num_segments": 0}
  t_sum = 0.0
  r_sum = 0.0
  for _, r_err, t_err, _ in err:
    t_sum += t_err
    r_sum += r_err
  return {"rte_pct": t_sum / len(err) * 100.0,
          "rre_deg_per_100m": r_sum / len(err) * 100.0 * 180.0 / math.pi,
          "num_segments": len(err)}


def umeyama(x, y, with_scale):
  """Umeyama (1991): R, t, c minimising (1/n) sum |y_i - (c R x_i + t)|^2.  x, y: [n, m]."""
  x = np.asarray(x, dtype=np.float64)
  y = np.asarray(y, dtype=np.float64)
  n, m = x.shape
  mu_x = np.zeros(m)
  mu_y = np.zeros(m)
  for i in range(n):
    mu_x += x[i] / n
    mu_y += y[i] / n
  sigma2_x = 0.0
  sigma_xy = np.zeros((m, m))
  for i in range(n):
    dx = x[i] - mu_x
    dy = y[i] - mu_y
    sigma2_x += dx @ dx / n
    sigma_xy += np.outer(dy, dx) / n
  u, d, vt = np.linalg.svd(sigma_xy)
  s = np.eye(m)
  if np.linalg.det(u) * np.linalg.det(vt) < 0:
    s[m - 1, m - 1] = -1.0
  r = u @ s @ vt
  c = np.trace(np.diag(d) @ s) / sigma2_x if with_scale else 1.0
  t = mu_y - c * r @ mu_x
  return r, t, c


def ate(gt_xyz, est_xyz, with_scale):
  r, t, c = umeyama(est_xyz, gt_xyz, with_scale)
  errs = []
  for i in range(len(gt_xyz)):
    p = c * r @ np.asarray(est_xyz[i], dtype=np.float64) + t
    errs.append(float(np.linalg.norm(np.asarray(gt_xyz[i], dtype=np.float64) - p)))
  sq = sum(e * e for e in errs)
  return {"mean": sum(errs) / len(errs), "rmse": math.sqrt(sq / len(errs)), "scale": c}


def scale_drift(gt, est, segment_m=10.0, min_step_m=0.01, straight_turn_deg=2.0):
  """Segments of segment_m GT path (end = first frame with path >= start + segment_m)."""
  gt = np.asarray(gt, dtype=np.float64)
  est = np.asarray(est, dtype=np.float64)
  dist = trajectory_distances(gt)
  seg_vals = []
  seg_path = []
  seg_turn = []
  start = 0
  end = 1
  while end < len(gt):
    if dist[end] - dist[start] >= segment_m:
      d_gt = float(np.linalg.norm(gt[end, :3, 3] - gt[start, :3, 3]))
      d_est = float(np.linalg.norm(est[end, :3, 3] - est[start, :3, 3]))
      if d_gt >= min_step_m:
        seg_vals.append(math.log2(max(d_est, 1e-9) / d_gt))
        seg_path.append(0.5 * (dist[start] + dist[end]))
        # rotation angle of R_start^T R_end: cos = (trace - 1) / 2
        trace = 0.0
        for i in range(3):
          for k in range(3):
            trace += gt[start, k, i] * gt[end, k, i]
        seg_turn.append(math.degrees(math.acos(min(1.0, max(-1.0, (trace - 1.0) / 2.0)))))
      start = end
    end += 1
  step_vals = []
  for k in range(len(gt) - 1):
    rel_gt = np.linalg.inv(gt[k + 1]) @ gt[k]
    rel_est = np.linalg.inv(est[k + 1]) @ est[k]
    n_gt = float(np.linalg.norm(rel_gt[:3, 3]))
    n_est = float(np.linalg.norm(rel_est[:3, 3]))
    if n_gt >= min_step_m:
      step_vals.append(math.log2(max(n_est, 1e-9) / n_gt))
  mean_abs = lambda v: sum(abs(a) for a in v) / len(v) if v else float("nan")
  straight = [v for v, a in zip(seg_vals, seg_turn) if a < straight_turn_deg]
  turning = [v for v, a in zip(seg_vals, seg_turn) if a >= straight_turn_deg]
  return {"scale_drift": mean_abs(seg_vals), "scale_drift_per_step": mean_abs(step_vals),
          "num_scale_segments": len(seg_vals), "segment_log2": np.array(seg_vals),
          "segment_path_m": np.array(seg_path), "segment_turn_deg": np.array(seg_turn),
          "scale_drift_straight": mean_abs(straight), "scale_drift_turning": mean_abs(turning),
          "num_straight_segments": len(straight)}


def planar_3dof(poses):
  """Yaw from ZYX Euler (R = Rz Ry Rx: yaw = atan2(r10, r00)); roll, pitch, z zeroed."""
  out = []
  for p in np.asarray(poses, dtype=np.float64):
    yaw = math.atan2(p[1, 0], p[0, 0])
    q = np.eye(4)
    q[0, 0] = math.cos(yaw)
    q[0, 1] = -math.sin(yaw)
    q[1, 0] = math.sin(yaw)
    q[1, 1] = math.cos(yaw)
    q[0, 3] = p[0, 3]
    q[1, 3] = p[1, 3]
    out.append(q)
  return np.stack(out)
