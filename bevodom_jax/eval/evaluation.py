"""Ordered inference over the test sequences, trajectories, metrics and the report.

For every test sequence: the BEV-ODOM relative poses of consecutive evaluated frames are chained
(P_{k+1} = P_k inv(T_{k+1<-k})) without any scale alignment and scored beside two baselines on the
same frames: the classical OpenCV monocular VO (scale set once from the first 10 m of GT, the
paper's protocol for scale-less methods) and the mean-training-motion predictor. Writes, under
`out_dir`: `<seq>.txt` / `<seq>_gt.txt` / `<seq>_classical.txt` / `<seq>_mean_motion.txt` (KITTI
format, camera-0 convention of the poses file, first line identity), the same as TUM files
(`.tum`, timestamps from times.txt), plots, `metrics.json` and `report.md`.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Callable, Iterable

import numpy as np
from tqdm import tqdm

from bevodom_jax import config as config_lib
from bevodom_jax import io_utils
from bevodom_jax import poses
from bevodom_jax.data import input_pipeline
from bevodom_jax.eval import classical
from bevodom_jax.eval import metrics as metrics_lib
from bevodom_jax.eval import plots
from bevodom_jax.eval import trajectory_io
from data_prep import kitti_layout

METHODS = ("bev_odom", "classical", "mean_motion")
_METHOD_TITLES = {"bev_odom": "BEV-ODOM (ours, no scale alignment)",
                  "classical": "Classical MVO (ORB/FAST+KLT, E-RANSAC; first-10 m GT scale)*",
                  "mean_motion": "Mean training motion"}

# predict_fn(batch) -> f[B, 3] (x, y, yaw) of T_{t+1<-t} for every row of the batch.
PredictFn = Callable[[dict[str, np.ndarray]], np.ndarray]


# Pairs whose GT moves less than this are left out of the log2 scale error (stops: the ratio of
# two near-zero lengths says nothing about scale).
SCALE_MIN_MOTION_M = 0.1


def pair_errors(pred_3dof: np.ndarray, gt_3dof: np.ndarray) -> dict[str, float]:
  """Mean per-pair errors of relative motions f[N, 3] (x, y, yaw) against the GT f[N, 3].

  Returns {"trans_err_m": mean |t_pred - t_gt|, "yaw_err_deg": mean |wrap(yaw_pred - yaw_gt)|,
  "log2_scale_err": mean |log2(|t_pred| / |t_gt|)| over pairs with |t_gt| >= 0.1 m, "pairs"}.
  """
  pred = np.asarray(pred_3dof, np.float64)
  gt = np.asarray(gt_3dof, np.float64)
  if pred.shape != gt.shape or pred.ndim != 2 or pred.shape[1] != 3 or not len(pred):
    raise ValueError(f"pair_errors: expected two f[N, 3] arrays with N > 0, got {pred.shape} and "
                     f"{gt.shape}")
  dyaw = poses.wrap_yaw_atan2(pred[:, 2] - gt[:, 2])
  d_pred = np.linalg.norm(pred[:, :2], axis=1)
  d_gt = np.linalg.norm(gt[:, :2], axis=1)
  moving = d_gt >= SCALE_MIN_MOTION_M
  log2 = np.abs(np.log2(np.maximum(d_pred[moving], 1e-6) / d_gt[moving]))
  return {"trans_err_m": float(np.mean(np.linalg.norm(pred[:, :2] - gt[:, :2], axis=1))),
          "yaw_err_deg": float(np.degrees(np.mean(np.abs(dyaw)))),
          "log2_scale_err": float(np.mean(log2)) if len(log2) else float("nan"),
          "pairs": int(len(pred))}


def predict_sequence(predict_fn: PredictFn, batches: Iterable[dict[str, np.ndarray]],
                     num_pairs: int, num_batches: int, desc: str = "") -> np.ndarray:
  """Runs `predict_fn` over ordered eval batches; returns f64[num_pairs, 3] (padding dropped)."""
  out = []
  for batch in tqdm(batches, total=num_batches, desc=desc, unit="batch", leave=False):
    pred = np.asarray(predict_fn(batch), np.float64)
    out.append(pred[np.asarray(batch["mask"], bool)])
  out = np.concatenate(out) if out else np.zeros((0, 3))
  if out.shape != (num_pairs, 3):
    raise RuntimeError(f"expected {num_pairs} predictions, got {out.shape[0]}")
  return out


def _classical_rel(kitti_root: str, sequence: str, frame_indices: np.ndarray,
                   rel_gt_ego: np.ndarray, cam_to_ego: np.ndarray) -> np.ndarray:
  """Classical VO on the native-resolution frames, in the ego frame, first-10 m scaled."""
  seq = kitti_layout.load_sequence(kitti_root, sequence)
  frames = (kitti_layout.load_image_rgb(seq.image_paths[i]) for i in frame_indices)
  rel_cam = classical.run_classical(
      tqdm(frames, total=len(frame_indices), desc=f"classical {sequence}", unit="frame",
           leave=False), seq.K)
  rel_ego = classical.camera_rel_to_ego(rel_cam, cam_to_ego)
  rel_ego, _ = classical.apply_first_10m_scale(rel_ego, rel_gt_ego)
  return rel_ego


def evaluate(cfg: config_lib.Config, predict_fn: PredictFn, tfrecord_root: str, kitti_root: str,
             out_dir: str, *, baselines: bool | None = None) -> dict[str, Any]:
  """Evaluates every `cfg.data.test_sequences` entry; returns (and writes) metrics.json's dict."""
  baselines = cfg.eval.baselines if baselines is None else baselines
  os.makedirs(out_dir, exist_ok=True)
  all_metrics: dict[str, Any] = {}
  for sequence in cfg.data.test_sequences:
    step = config_lib.eval_frame_step(cfg.data, sequence)
    data = input_pipeline.eval_dataset(tfrecord_root, cfg.data, sequence,
                                       batch_size=cfg.eval.batch_size, frame_step=step)
    seq_meta = kitti_layout.load_sequence(kitti_root, sequence)
    gt = poses.relative_to_first(data.ego_poses)  # 6-DoF ego poses of the evaluated frames
    rel_gt = np.linalg.inv(gt[1:]) @ gt[:-1]  # T_{k+1<-k}, 6-DoF
    rel = {"bev_odom": poses.se3_from_xyyaw(predict_sequence(
        predict_fn, data, data.num_pairs, data.num_batches, desc=f"eval {sequence}"))}
    if baselines:
      mean = input_pipeline.mean_motion(tfrecord_root, cfg.data.train_sequences, step)
      rel["mean_motion"] = np.broadcast_to(poses.se3_from_xyyaw(mean),
                                           rel["bev_odom"].shape).copy()
      rel["classical"] = _classical_rel(kitti_root, sequence, data.frame_indices, rel_gt,
                                        seq_meta.cam_to_ego)
    # Scored on exactly the camera-0 trajectories written to the files (the devkit convention),
    # so that metrics.json can be recomputed from them; 3-DoF = their ground-plane projection.
    gt_cam0 = trajectory_io.ego_to_cam0_trajectory(gt, seq_meta.cam_to_ego, seq_meta.cam2_offset)
    trajectory_io.write_kitti(os.path.join(out_dir, f"{sequence}_gt.txt"), gt_cam0)
    trajectory_io.write_tum(os.path.join(out_dir, f"{sequence}_gt.tum"), data.timestamps, gt_cam0)
    seq_metrics, tracks, scales = {}, {}, {}
    for method, r in rel.items():
      est = metrics_lib.chain_relative(r)
      cam0 = trajectory_io.ego_to_cam0_trajectory(est, seq_meta.cam_to_ego, seq_meta.cam2_offset)
      suffix = "" if method == "bev_odom" else f"_{method}"
      trajectory_io.write_kitti(os.path.join(out_dir, f"{sequence}{suffix}.txt"), cam0)
      trajectory_io.write_tum(os.path.join(out_dir, f"{sequence}{suffix}.tum"), data.timestamps,
                              cam0)
      seq_metrics[method] = metrics_lib.evaluate_trajectory(
          gt_cam0, cam0, cfg.eval.scale_segment_m, pose_frame="cam")
      # Per-pair errors between consecutive evaluated frames (ground plane, no alignment).
      seq_metrics[method]["pair"] = pair_errors(poses.se3_to_3dof(r), data.rel_3dof)
      tracks[method] = est[:, :2, 3]
      sd = metrics_lib.scale_drift(gt_cam0, cam0, segment_m=cfg.eval.scale_segment_m)
      scales[method] = (np.asarray(sd["segment_path_m"]), np.asarray(sd["segment_log2"]))
    plots.plot_trajectories(os.path.join(out_dir, f"{sequence}_trajectory.png"), tracks,
                            gt[:, :2, 3], f"sequence {sequence}: ground plane (ego x, y), m")
    plots.plot_scale_drift(os.path.join(out_dir, f"{sequence}_scale.png"), scales,
                           f"sequence {sequence}: log2 scale factor per "
                           f"{cfg.eval.scale_segment_m:g} m of GT path")
    for method_metrics in seq_metrics.values():
      for dof in ("3dof", "6dof"):
        method_metrics[dof].update(frame_step=step, num_pairs=int(data.num_pairs))
    all_metrics[sequence] = seq_metrics
  io_utils.write_atomic(os.path.join(out_dir, "metrics.json"),
                        json.dumps(_json_ready(all_metrics), indent=2) + "\n")
  io_utils.write_atomic(os.path.join(out_dir, "report.md"), report_markdown(all_metrics, cfg))
  return all_metrics


def _fmt(x: Any, digits: int = 2) -> str:
  if x is None or (isinstance(x, float) and not math.isfinite(x)):
    return "n/a"
  return f"{x:.{digits}f}"


def report_markdown(all_metrics: dict[str, Any], cfg: config_lib.Config) -> str:
  """Per test sequence, a table in the layout of the paper's Table I (plus scale drift)."""
  lines = [f"# BEV-ODOM evaluation ({cfg.name})", "",
           "RTE / RRE: KITTI devkit (100-800 m, every 10th evaluated frame). ATE: mean translation "
           "error after SE(3) (and Sim(3), dagger) Umeyama alignment; RMSE in metrics.json. "
           f"D_scale: mean |log2(d / d_gt)| over consecutive {cfg.eval.scale_segment_m:g} m "
           "stretches of GT path, d = straight-line displacement (paper eq. 5); straight: "
           f"the GT turns < {metrics_lib.STRAIGHT_TURN_DEG:g} deg over the stretch. "
           "BEV-ODOM is never scale-aligned; * = scaled once by the first 10 m of GT.", ""]
  for sequence, seq_metrics in all_metrics.items():
    info = seq_metrics["bev_odom"]["6dof"]
    lines += [f"## Sequence {sequence} (frame step {info['frame_step']}, "
              f"{info['num_pairs']} pairs, {_fmt(info['gt_path_length_m'], 0)} m of GT path)", ""]
    for dof in ("3dof", "6dof"):
      lines += [f"**{dof.upper()}**", "",
                "| method | RTE (%) | RRE (deg/100 m) | ATE SE(3) (m) | ATE Sim(3)^dagger (m) "
                "| D_scale | D_scale straight / turning (segments) | D_scale per step |",
                "|---|---|---|---|---|---|---|---|"]
      for method in METHODS:
        if method not in seq_metrics:
          continue
        m = seq_metrics[method][dof]
        lines.append(f"| {_METHOD_TITLES[method]} | {_fmt(m['rte_pct'])} | "
                     f"{_fmt(m['rre_deg_per_100m'])} | {_fmt(m['ate_se3_mean_m'])} | "
                     f"{_fmt(m['ate_sim3_mean_m'])} | {_fmt(m['scale_drift'], 4)} | "
                     f"{_fmt(m['scale_drift_straight'], 4)} / "
                     f"{_fmt(m['scale_drift_turning'], 4)} ({m['num_straight_segments']} / "
                     f"{m['num_scale_segments'] - m['num_straight_segments']}) | "
                     f"{_fmt(m['scale_drift_per_step'], 4)} |")
      lines.append("")
    lines += ["**Per pair** (consecutive evaluated frames, ground plane, no alignment)", "",
              "| method | translation error (m) | yaw error (deg) | abs log2 scale error |",
              "|---|---|---|---|"]
    for method in METHODS:
      if method in seq_metrics:
        m = seq_metrics[method]["pair"]
        lines.append(f"| {_METHOD_TITLES[method]} | {_fmt(m['trans_err_m'], 3)} | "
                     f"{_fmt(m['yaw_err_deg'], 3)} | {_fmt(m['log2_scale_err'], 3)} |")
    lines.append("")
    lines += [f"![trajectory]({sequence}_trajectory.png) ![scale]({sequence}_scale.png)", ""]
  return "\n".join(lines) + "\n"


def _json_ready(x: Any) -> Any:
  """NumPy scalars -> Python numbers, non-finite floats -> None (JSON null), recursively."""
  if isinstance(x, dict):
    return {k: _json_ready(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_json_ready(v) for v in x]
  if isinstance(x, (np.floating, float)):
    return float(x) if math.isfinite(float(x)) else None
  if isinstance(x, np.integer):
    return int(x)
  return x
