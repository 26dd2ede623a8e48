"""Classical monocular VO baseline (OpenCV): FAST + KLT tracks -> essential matrix -> pose.

Per consecutive pair of evaluated frames: FAST corners in the first frame (bucketed on a grid so
they spread over the image), pyramidal Lucas-Kanade tracking into the second frame with a
forward-backward check, `cv2.findEssentialMat` (USAC_ACCURATE: RANSAC with local optimisation;
plain RANSAC gave up to 6 deg translation-direction errors on the synthetic test scenes against
< 2 deg, since it never refines E on its inliers) and `cv2.recoverPose` (cheirality). The
result is the camera-frame `T_{k+1<-k}` with a unit-norm translation (monocular: no scale). One
global scale is then set from the first 10 m of GT path (`apply_first_10m_scale`, paper table
footnote *).

Degenerate pairs (documented in DESIGN.md):
- "stationary": the median track displacement is below `min_flow_px` -> identity (no motion; a
  stopped car must not keep moving).
- "few_tracks" / "essential_failed" / "few_inliers": too few tracks, no essential matrix, or too
  few cheirality inliers -> the previous pair's motion is repeated (constant velocity), or the
  identity when there is no previous motion.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable

import cv2
import numpy as np

from bevodom_jax import poses as poses_lib


@dataclasses.dataclass(frozen=True)
class ClassicalVOParams:
  max_features: int = 2000
  fast_threshold: int = 20
  grid_rows: int = 4  # corners are bucketed so each grid cell keeps its strongest ones
  grid_cols: int = 8
  klt_window: int = 21
  klt_levels: int = 3
  # Forward-backward KLT consistency: tracks whose round trip misses by more are dropped.
  max_fb_error_px: float = 1.0
  min_tracks: int = 30
  min_flow_px: float = 0.5
  # "usac_accurate" (default), "usac_magsac", "ransac" or "lmeds" (cv2.findEssentialMat method).
  essential_method: str = "usac_accurate"
  ransac_prob: float = 0.999
  ransac_threshold_px: float = 1.0
  min_inliers: int = 20


def _as_gray_u8(frame: Any) -> np.ndarray:
  img = np.asarray(frame)
  if img.ndim == 3 and img.shape[2] == 3:
    img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
  if img.ndim != 2:
    raise ValueError(f"expected a grayscale u8[H, W] (or RGB u8[H, W, 3]) frame, got {img.shape}")
  if img.dtype != np.uint8:
    if np.issubdtype(img.dtype, np.floating) and img.max() <= 1.0:
      img = img * 255.0
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
  return np.ascontiguousarray(img)


def detect_features(gray: np.ndarray, params: ClassicalVOParams) -> np.ndarray:
  """FAST corners, the strongest per grid cell, f32[N, 1, 2] pixel coordinates."""
  fast = cv2.FastFeatureDetector_create(threshold=params.fast_threshold, nonmaxSuppression=True)
  keypoints = fast.detect(gray, None)
  h, w = gray.shape
  per_cell = max(1, params.max_features // (params.grid_rows * params.grid_cols))
  cells: dict[tuple[int, int], list] = {}
  for kp in keypoints:
    cell = (min(int(kp.pt[1] * params.grid_rows / h), params.grid_rows - 1),
            min(int(kp.pt[0] * params.grid_cols / w), params.grid_cols - 1))
    cells.setdefault(cell, []).append(kp)
  chosen = []
  for kps in cells.values():
    kps.sort(key=lambda k: -k.response)
    chosen.extend(kps[:per_cell])
  return np.array([kp.pt for kp in chosen], dtype=np.float32).reshape(-1, 1, 2)


def track_features(gray0: np.ndarray, gray1: np.ndarray, points0: np.ndarray,
                   params: ClassicalVOParams) -> tuple[np.ndarray, np.ndarray]:
  """KLT from frame 0 to frame 1 with a forward-backward check -> (p0 f32[M, 2], p1 f32[M, 2])."""
  if points0.shape[0] == 0:
    return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
  lk = dict(winSize=(params.klt_window, params.klt_window), maxLevel=params.klt_levels,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
  points1, status1, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, points0, None, **lk)
  back, status0, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, points1, None, **lk)
  fb_error = np.linalg.norm((back - points0).reshape(-1, 2), axis=1)
  h, w = gray1.shape
  p1 = points1.reshape(-1, 2)
  inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
  good = (status1.reshape(-1) == 1) & (status0.reshape(-1) == 1) & inside & (
      fb_error < params.max_fb_error_px)
  return points0.reshape(-1, 2)[good], p1[good]


def estimate_pair(gray0: np.ndarray, gray1: np.ndarray, K: Any,
                  params: ClassicalVOParams = ClassicalVOParams()
                  ) -> tuple[np.ndarray | None, str]:
  """Relative camera pose of one pair.

  Args:
    gray0, gray1: u8[H, W] frames k and k+1; K: f64[3, 3] intrinsics of both.
  Returns:
    (T f64[4, 4] = T_{k+1<-k} with unit-norm translation, "ok"), or (identity, "stationary"),
    or (None, reason) when the pair gives no pose ("few_tracks", "essential_failed",
    "few_inliers").
  """
  K = np.asarray(K, dtype=np.float64)
  if K.shape != (3, 3):
    raise ValueError(f"K: expected f64[3, 3], got {K.shape}")
  p0, p1 = track_features(gray0, gray1, detect_features(gray0, params), params)
  if p0.shape[0] < params.min_tracks:
    return None, "few_tracks"
  if np.median(np.linalg.norm(p1 - p0, axis=1)) < params.min_flow_px:
    return np.eye(4), "stationary"
  methods = {"usac_accurate": cv2.USAC_ACCURATE, "usac_magsac": cv2.USAC_MAGSAC,
             "ransac": cv2.RANSAC, "lmeds": cv2.LMEDS}
  if params.essential_method not in methods:
    raise ValueError(f"ClassicalVOParams.essential_method: expected one of {sorted(methods)}, "
                     f"got {params.essential_method!r}")
  E, mask = cv2.findEssentialMat(p0, p1, K, method=methods[params.essential_method],
                                 prob=params.ransac_prob, threshold=params.ransac_threshold_px)
  if E is None or E.shape != (3, 3):  # several stacked 3x3 solutions are not resolved here
    return None, "essential_failed"
  inliers, R, t, _ = cv2.recoverPose(E, p0, p1, K, mask=mask)
  if inliers < params.min_inliers:
    return None, "few_inliers"
  # recoverPose gives x_1 = R x_0 + t for points in the two camera frames, i.e. T_{k+1<-k}.
  pose = np.eye(4)
  pose[:3, :3] = R
  pose[:3, 3] = t.reshape(3) / np.linalg.norm(t)
  return pose, "ok"


def run_classical(frames_iter: Iterable[Any], K: Any,
                  params: ClassicalVOParams = ClassicalVOParams(), *,
                  return_status: bool = False):
  """Classical VO over a frame sequence.

  Args:
    frames_iter: iterable of N frames, u8[H, W] grayscale or u8[H, W, 3] RGB (the evaluated,
      possibly subsampled, frames in order).
    K: f64[3, 3] intrinsics (same for every frame).
    params: tracking / RANSAC settings.
    return_status: also return the per-pair status strings.
  Returns:
    f64[N-1, 4, 4] camera-frame `T_{k+1<-k}` (unit-norm translation, zero when stationary), and
    with `return_status` a list of N-1 statuses ("ok", "stationary", or the failure reason, in
    which case the previous motion, or the identity, was used).
  """
  rel, status = [], []
  previous = None
  last_motion = np.eye(4)
  for frame in frames_iter:
    gray = _as_gray_u8(frame)
    if previous is not None:
      pose, why = estimate_pair(previous, gray, K, params)
      if pose is None:
        pose = last_motion.copy()  # constant-velocity fallback (identity before any motion)
      elif why == "ok":
        last_motion = pose
      rel.append(pose)
      status.append(why)
    previous = gray
  if not rel:
    raise ValueError("run_classical needs at least 2 frames")
  rel = np.stack(rel)
  return (rel, status) if return_status else rel


def apply_first_10m_scale(rel_est: Any, rel_gt: Any, metres: float = 10.0
                          ) -> tuple[np.ndarray, float]:
  """One global scale for an up-to-scale estimate, from the first `metres` of GT path.

  n = the fewest leading steps whose GT path length reaches `metres` (all steps when the GT is
  shorter); scale = GT path length / estimated path length over those n steps (sums of the
  relative translation norms). Every estimated translation is multiplied by that scale.

  Args:
    rel_est, rel_gt: f64[M, 4, 4] relative poses `T_{k+1<-k}` in the same frame convention.
  Returns:
    (scaled rel_est f64[M, 4, 4], scale).
  """
  rel_est = np.array(rel_est, dtype=np.float64)
  rel_gt = np.asarray(rel_gt, dtype=np.float64)
  if rel_est.shape != rel_gt.shape or rel_est.ndim != 3 or rel_est.shape[1:] != (4, 4):
    raise ValueError(f"expected two f64[M, 4, 4] relative pose arrays of one shape, got "
                     f"{rel_est.shape} and {rel_gt.shape}")
  gt_path = np.cumsum(np.linalg.norm(rel_gt[:, :3, 3], axis=1))
  n = min(int(np.searchsorted(gt_path, metres, side="left")) + 1, rel_gt.shape[0])
  est_len = float(np.sum(np.linalg.norm(rel_est[:n, :3, 3], axis=1)))
  if est_len <= 0.0:
    raise ValueError(f"the estimate does not move over the first {n} steps ({metres} m of GT): "
                     "no scale can be set")
  scale = float(gt_path[n - 1]) / est_len
  rel_est[:, :3, 3] *= scale
  return rel_est, scale


def camera_rel_to_ego(rel_cam: Any, cam_to_ego: Any) -> np.ndarray:
  """Camera-frame relative poses -> ego frame, `C T C^-1` (camera at the ego origin, DESIGN.md)."""
  return poses_lib.cam_to_ego_frame(rel_cam, cam_to_ego)
