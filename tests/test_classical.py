"""Classical OpenCV VO baseline on rendered synthetic views with a known motion."""

import math

import cv2
import numpy as np
import pytest

from bevodom_jax.eval import classical

K = np.array([[300.0, 0.0, 239.5], [0.0, 300.0, 179.5], [0.0, 0.0, 1.0]])
HW = (360, 480)


def _rot_y(angle):
  c, s = math.cos(angle), math.sin(angle)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _pose(rot, trans):
  out = np.eye(4)
  out[:3, :3] = rot
  out[:3, 3] = trans
  return out


def _scene(seed=0, n=1500):
  rng = np.random.default_rng(seed)
  points = np.stack([rng.uniform(-12, 12, n), rng.uniform(-4, 4, n), rng.uniform(5, 30, n)], 1)
  return points, rng.uniform(120, 250, n)


def _render(points, intensity, cam_from_world):
  """Grey discs (radius shrinking with depth), painted far to near, slightly blurred: u8[H, W]."""
  h, w = HW
  img = np.full((h, w), 60, np.float32)
  pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
  for i in np.argsort(-pc[:, 2]):
    x, y, z = pc[i]
    if z < 0.5:
      continue
    u, v = K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]
    if -5 < u < w + 5 and -5 < v < h + 5:
      radius = 40.0 / z + 1.5
      cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), int(round(radius * 16)),
                 float(intensity[i]), -1, cv2.LINE_AA, 4)  # 4 fractional bits: sub-pixel
  return np.clip(cv2.GaussianBlur(img, (0, 0), 1.0), 0, 255).astype(np.uint8)


def _angle_deg(rot):
  return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(rot) - 1) / 2))))


@pytest.mark.parametrize("yaw_deg, trans", [(3.0, [0.3, 0.05, -1.0]), (-2.0, [-0.8, 0.0, -0.4])])
def test_recovers_known_motion(yaw_deg, trans):
  points, intensity = _scene()
  truth = _pose(_rot_y(math.radians(yaw_deg)), trans)  # T_{1<-0}: x_1 = R x_0 + t
  img0 = _render(points, intensity, np.eye(4))
  img1 = _render(points, intensity, truth)
  pose, status = classical.estimate_pair(img0, img1, K)
  assert status == "ok"
  assert _angle_deg(pose[:3, :3].T @ truth[:3, :3]) < 1.0
  np.testing.assert_allclose(np.linalg.norm(pose[:3, 3]), 1.0, rtol=1e-9)
  direction = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
  assert math.degrees(math.acos(min(1.0, pose[:3, 3] @ direction))) < 3.0


def test_run_classical_sequence_and_degenerate_pairs():
  points, intensity = _scene(seed=1)
  step = _pose(_rot_y(math.radians(1.5)), [0.1, 0.0, -1.0])
  p0, p1 = np.eye(4), step
  frames = [_render(points, intensity, p0), _render(points, intensity, p1)]
  frames.append(frames[-1].copy())  # the car stops: stationary pair
  frames.append(np.full(HW, 60, np.uint8))  # a blank frame: no tracks
  rgb = [np.repeat(f[..., None], 3, axis=2) for f in frames]  # RGB input is converted
  rel, status = classical.run_classical(iter(rgb), K, return_status=True)
  assert rel.shape == (3, 4, 4)
  assert status == ["ok", "stationary", "few_tracks"]
  assert _angle_deg(rel[0, :3, :3].T @ step[:3, :3]) < 1.0
  np.testing.assert_array_equal(rel[1], np.eye(4))
  np.testing.assert_array_equal(rel[2], rel[0])  # constant-velocity fallback
  with pytest.raises(ValueError, match="at least 2 frames"):
    classical.run_classical([frames[0]], K)


def test_unknown_essential_method_is_rejected():
  points, intensity = _scene()
  img0 = _render(points, intensity, np.eye(4))
  img1 = _render(points, intensity, _pose(np.eye(3), [0.3, 0.0, -1.0]))
  params = classical.ClassicalVOParams(essential_method="ransack")
  with pytest.raises(ValueError, match="essential_method"):
    classical.estimate_pair(img0, img1, K, params)


def test_first_frame_failure_falls_back_to_identity():
  blank = np.full(HW, 60, np.uint8)
  rel, status = classical.run_classical([blank, blank], K, return_status=True)
  assert status == ["few_tracks"]
  np.testing.assert_array_equal(rel[0], np.eye(4))


def test_apply_first_10m_scale():
  gt_steps = [2.0, 3.0, 4.0, 2.5, 1.0, 7.0]  # GT path reaches 10 m after 4 steps (11.5 m)
  rel_gt = np.stack([_pose(np.eye(3), [0, 0, -d]) for d in gt_steps])
  est_steps = [1.0, 1.0, 1.0, 2.0, 1.0, 1.0]
  rel_est = np.stack([_pose(_rot_y(0.01), [0, 0, -d]) for d in est_steps])
  scaled, scale = classical.apply_first_10m_scale(rel_est, rel_gt)
  np.testing.assert_allclose(scale, 11.5 / 5.0, rtol=1e-12)
  np.testing.assert_allclose(scaled[:, 2, 3], -scale * np.array(est_steps), rtol=1e-12)
  np.testing.assert_array_equal(scaled[:, :3, :3], rel_est[:, :3, :3])
  np.testing.assert_array_equal(rel_est[:, 2, 3], -np.array(est_steps))  # input untouched
  # GT shorter than 10 m: all steps are used.
  _, short = classical.apply_first_10m_scale(rel_est[:2], rel_gt[:2])
  np.testing.assert_allclose(short, 5.0 / 2.0, rtol=1e-12)
  with pytest.raises(ValueError, match="does not move"):
    classical.apply_first_10m_scale(np.tile(np.eye(4), (6, 1, 1)), rel_gt)


def test_camera_rel_to_ego():
  cam_to_ego = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])
  # Driving 1 m forward while turning left (CCW seen from above) by 2 degrees.
  yaw = math.radians(2.0)
  ego_motion = np.eye(4)  # pose of frame k+1 in frame k, ego axes
  ego_motion[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                        [0, 0, 1]]
  ego_motion[:3, 3] = [1.0, 0.0, 0.0]
  rel_ego_want = np.linalg.inv(ego_motion)  # T_{k+1<-k}
  # The same motion in camera axes: forward is +z, a left turn is a rotation about -y.
  cam_motion = _pose(_rot_y(-yaw), [0.0, 0.0, 1.0])
  got = classical.camera_rel_to_ego(np.linalg.inv(cam_motion)[None], cam_to_ego)
  np.testing.assert_allclose(got[0], rel_ego_want, atol=1e-12)
