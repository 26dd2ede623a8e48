"""bevodom_jax.poses: the rig constant, yaw, SE(2)/SE(3), relative motion, chaining, frames."""

import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevodom_jax import geometry, poses
from bevodom_jax.eval import metrics
from data_prep import kitti_layout

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _rot(axis: str, angle: float) -> np.ndarray:
  c, s = math.cos(angle), math.sin(angle)
  return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
          "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
          "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def _se3(rot: np.ndarray, t) -> np.ndarray:
  out = np.eye(4)
  out[:3, :3], out[:3, 3] = rot, t
  return out


def _random_trajectory(rng, n: int) -> np.ndarray:
  """f64[n, 4, 4] 6-DoF poses (random yaw / small roll, pitch, random positions)."""
  return np.stack([_se3(_rot("z", rng.uniform(-math.pi, math.pi)) @ _rot("y", rng.uniform(-0.2, 0.2))
                        @ _rot("x", rng.uniform(-0.2, 0.2)), rng.normal(size=3) * 20)
                   for _ in range(n)])


# ---------------------------------------------------------------------------------------------
# The camera -> ego rig.


def test_cam_to_ego_maps_kitti_camera_axes_to_ego_axes():
  c = poses.CAM_TO_EGO
  assert c.dtype == np.float64 and c.shape == (4, 4) and not c.flags.writeable
  forward, right, down = [0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0]
  np.testing.assert_array_equal(c @ forward, [1, 0, 0, 0])  # camera z forward -> ego x forward
  np.testing.assert_array_equal(c @ right, [0, -1, 0, 0])  # camera x right -> ego -y (y is left)
  np.testing.assert_array_equal(c @ down, [0, 0, -1, 0])  # camera y down -> ego -z (z is up)
  np.testing.assert_array_equal(c @ [0, 0, 0, 1], [0, 0, 0, 1])  # camera at the ego origin
  assert np.linalg.det(c[:3, :3]) == 1.0  # a rotation, not a reflection
  # Every old spelling is this matrix (geometry keeps float32 for the model).
  np.testing.assert_array_equal(geometry.CAM_TO_EGO, c)
  assert geometry.CAM_TO_EGO.dtype == np.float32 and not geometry.CAM_TO_EGO.flags.writeable
  np.testing.assert_array_equal(kitti_layout.CAM_TO_EGO, c)
  np.testing.assert_array_equal(metrics._CAM_TO_EGO_ROT, c[:3, :3])
  with pytest.raises(ValueError):
    poses.CAM_TO_EGO[0, 0] = 1.0


def test_kitti_camera_motion_to_ego():
  """Camera 0 drives 1 m along its z axis while turning left by theta (its z swings to -x)."""
  theta = 0.3
  cam0 = np.stack([np.eye(4), _se3(_rot("y", -theta), [0.0, 0.0, 1.0])])
  assert (cam0[1, :3, :3] @ [0, 0, 1])[0] < 0  # the optical axis swings to the left (x is right)
  ego = poses.cam0_to_ego(cam0, np.zeros(3))
  np.testing.assert_allclose(ego[1], poses.se3_from_3dof(1.0, 0.0, theta), atol=1e-12)
  np.testing.assert_allclose(poses.se3_to_3dof(ego[1]), [1.0, 0.0, theta], atol=1e-12)
  # A camera-frame motion is the same motion in ego axes: 1 m forward, yaw +theta.
  np.testing.assert_allclose(poses.cam_to_ego_frame(cam0[1]), ego[1], atol=1e-12)
  np.testing.assert_allclose(poses.ego_to_cam_frame(ego[1]), cam0[1], atol=1e-12)
  # Camera 2 sits at X_cam0 = -t2: with t2 = (b, 0, 0) (b > 0: camera 2 left of camera 0 in
  # KITTI), the ego origin of frame 0 is b to the left of camera 0, i.e. ego y = +b.
  b = 0.06
  ego_b = poses.cam0_to_ego(cam0, [b, 0.0, 0.0])
  np.testing.assert_allclose(ego_b[0], poses.se3_from_3dof(0.0, b, 0.0), atol=1e-12)
  # ... and frame 1's cam2 centre is cam0's centre + R (-t2), seen in ego axes.
  centre = cam0[1, :3, :3] @ [-b, 0.0, 0.0] + cam0[1, :3, 3]
  np.testing.assert_allclose(ego_b[1, :3, 3], poses.CAM_TO_EGO[:3, :3] @ centre, atol=1e-12)
  np.testing.assert_allclose(poses.ego_to_cam0(ego_b, [b, 0.0, 0.0]), cam0, atol=1e-12)


def test_camera_ego_round_trips_and_validation():
  rng = np.random.default_rng(0)
  cam0 = _random_trajectory(rng, 9)
  t2 = np.array([0.06, -0.0003, 0.0027])
  ego = poses.cam0_to_ego(cam0, t2)
  np.testing.assert_allclose(poses.ego_to_cam0(ego, t2), cam0, atol=1e-10)
  np.testing.assert_allclose(poses.ego_to_cam_frame(poses.cam_to_ego_frame(cam0)), cam0, atol=1e-12)
  # The same as the KITTI reader's documented formula, E = C P0 [I | -t2] inv(C).
  shift = np.eye(4)
  shift[:3, 3] = -t2
  c = poses.CAM_TO_EGO
  np.testing.assert_allclose(ego, c @ cam0 @ shift @ c.T, atol=1e-12)
  # A non-trivial rig (camera pitched and raised) goes through the same formula.
  rig = _se3(_rot("y", 0.1), [0.0, 0.0, 1.6]) @ poses.CAM_TO_EGO
  np.testing.assert_allclose(poses.cam0_to_ego(cam0, t2, rig),
                             rig @ cam0 @ shift @ np.linalg.inv(rig), atol=1e-10)
  with pytest.raises(ValueError, match="cam2_offset"):
    poses.cam0_to_ego(cam0, [0.0, 0.0])
  with pytest.raises(ValueError, match="cam_to_ego"):
    poses.ego_to_cam0(ego, t2, np.eye(3))
  with pytest.raises(ValueError, match=r"poses\.cam_to_ego_frame: expected an array \[\.\.\., 4, 4\]"):
    poses.cam_to_ego_frame(np.eye(3))


# ---------------------------------------------------------------------------------------------
# Yaw.


def test_wrap_yaw_boundaries():
  pi = math.pi
  got = poses.wrap_yaw(np.array([pi, -pi, 0.0, pi / 2, -pi / 2, 3 * pi / 2, -3 * pi / 2, 2 * pi]))
  np.testing.assert_allclose(got, [-pi, -pi, 0.0, pi / 2, -pi / 2, -pi / 2, pi / 2, 0.0],
                             atol=1e-12)
  assert poses.wrap_yaw(np.float64(pi)) == -pi  # [-pi, pi): pi goes to -pi exactly
  assert poses.wrap_yaw(np.float64(-pi)) == -pi
  # atan2 form: [-pi, pi], +-pi keep their sign.
  assert poses.wrap_yaw_atan2(np.float64(pi)) == pi
  assert poses.wrap_yaw_atan2(np.float64(-pi)) == -pi
  # Dense sweep: both in range, both congruent to the input mod 2 pi, equal away from +-pi.
  a = np.linspace(-20.0, 20.0, 100001)
  w, w2 = poses.wrap_yaw(a), poses.wrap_yaw_atan2(a)
  assert w.min() >= -pi and w.max() < pi and np.abs(w2).max() <= pi
  np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
  np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
  inner = np.abs(np.abs(w) - pi) > 1e-9
  np.testing.assert_allclose(w[inner], w2[inner], atol=1e-12)
  # Old spellings.
  np.testing.assert_array_equal(kitti_layout.wrap_angle(a), w)
  np.testing.assert_array_equal(geometry.yaw_wrap(a), w)


def test_cossin_round_trip():
  yaw = np.linspace(-math.pi + 1e-6, math.pi, 97)
  cs = poses.yaw_to_cossin(yaw)
  assert cs.shape == (97, 2)
  np.testing.assert_allclose(np.hypot(cs[:, 0], cs[:, 1]), 1.0, atol=1e-15)
  np.testing.assert_allclose(poses.cossin_to_yaw(2.5 * cs), yaw, atol=1e-12)  # any length
  np.testing.assert_allclose(poses.cossin_to_yaw(np.array([[-1.0, 0.0], [0.0, 1.0], [0.0, -2.0]])),
                             [math.pi, math.pi / 2, -math.pi / 2], atol=0)


# ---------------------------------------------------------------------------------------------
# SE(2) / 3-DoF <-> SE(3).


def test_3dof_se3_3dof_round_trip():
  rng = np.random.default_rng(1)
  p = np.column_stack([rng.uniform(-100, 100, (50, 2)), rng.uniform(-math.pi, math.pi, 50)])
  T = poses.se3_from_xyyaw(p)
  assert T.shape == (50, 4, 4) and T.dtype == np.float64
  np.testing.assert_array_equal(T, poses.se3_from_3dof(p[:, 0], p[:, 1], p[:, 2]))
  np.testing.assert_allclose(poses.se3_to_3dof(T), p, atol=1e-12)
  # A rotation about z only, translation in the plane, homogeneous last row.
  np.testing.assert_allclose(np.swapaxes(T[:, :3, :3], 1, 2) @ T[:, :3, :3],
                             np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12)
  np.testing.assert_array_equal(T[:, 2], np.broadcast_to([0.0, 0.0, 1.0, 0.0], (50, 4)))
  np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (50, 4)))
  # SE(2) 3x3 is the same transform.
  S = poses.se2_matrix(p[:, 0], p[:, 1], p[:, 2])
  np.testing.assert_array_equal(S[:, :2, :2], T[:, :2, :2])
  np.testing.assert_array_equal(S[:, :2, 2], T[:, :2, 3])
  np.testing.assert_allclose(poses.yaw_from_matrix(S), p[:, 2], atol=1e-12)
  # Yaw outside [-pi, pi] comes back wrapped.
  np.testing.assert_allclose(poses.se3_to_3dof(poses.se3_from_3dof(1.0, 2.0, 2 * math.pi + 0.5)),
                             [1.0, 2.0, 0.5], atol=1e-12)
  # Leading axes broadcast.
  assert poses.se3_from_3dof(np.zeros((2, 1)), np.zeros(3), 0.0).shape == (2, 3, 4, 4)


def test_planar_projection_drops_z_roll_pitch():
  yaw, pitch, roll = 2.5, 0.2, -0.15
  T = _se3(_rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll), [3.0, -4.0, 1.7])
  np.testing.assert_allclose(poses.se3_to_3dof(T), [3.0, -4.0, yaw], atol=1e-12)
  np.testing.assert_allclose(poses.planar_se3(T), poses.se3_from_3dof(3.0, -4.0, yaw), atol=1e-12)
  np.testing.assert_array_equal(metrics.planar_3dof(T[None])[0], poses.planar_se3(T))
  with pytest.raises(ValueError, match=r"se3_to_3dof: expected an array \[\.\.\., 4, 4\]"):
    poses.se3_to_3dof(np.eye(3))


# ---------------------------------------------------------------------------------------------
# Relative motion and chaining.


def test_forward_while_turning_left_hand_worked():
  """1 m forward while turning left by theta, from an arbitrary world pose."""
  theta = 0.25
  E_t = poses.se3_from_3dof(10.0, 5.0, 0.7)
  E_t1 = E_t @ poses.se3_from_3dof(1.0, 0.0, theta)
  # The motion seen from frame t: ego x = +1, y = 0, yaw = +theta.
  np.testing.assert_allclose(poses.se3_to_3dof(poses.relative_pose(E_t1, E_t)), [1.0, 0.0, theta],
                             atol=1e-12)
  # The target T_{t+1<-t} maps frame-t points into frame t+1: frame t's origin lies 1 m behind,
  # rotated by -theta.
  rel = poses.relative_pose(E_t, E_t1)
  want = [-math.cos(theta), math.sin(theta), -theta]
  np.testing.assert_allclose(poses.se3_to_3dof(rel), want, atol=1e-12)
  np.testing.assert_allclose(poses.relative_pose(E_t, E_t1, rigid=False), rel, atol=1e-12)
  p_t, p_t1 = poses.se3_to_3dof(E_t), poses.se3_to_3dof(E_t1)
  np.testing.assert_allclose(poses.relative_3dof(p_t, p_t1), want, atol=1e-12)
  np.testing.assert_allclose(poses.relative_3dof(p_t, p_t1, wrap=poses.wrap_yaw_atan2), want,
                             atol=1e-12)
  # A static point 5 m ahead at t is (5 - 1) m ahead, seen rotated by -theta, at t+1.
  point = rel @ [5.0, 0.0, 0.0, 1.0]
  np.testing.assert_allclose(point[:2], [4.0 * math.cos(theta), -4.0 * math.sin(theta)], atol=1e-12)


def test_relative_3dof_matches_se3_product_and_wrap_choice():
  rng = np.random.default_rng(2)
  p_t = np.column_stack([rng.uniform(-50, 50, (64, 2)), rng.uniform(-math.pi, math.pi, 64)])
  p_t1 = p_t + np.column_stack([rng.uniform(-3, 3, (64, 2)), rng.uniform(-2.0, 2.0, 64)])
  got = poses.relative_3dof(p_t, p_t1)
  via_se3 = poses.se3_to_3dof(poses.relative_pose(poses.se3_from_xyyaw(p_t),
                                                  poses.se3_from_xyyaw(p_t1)))
  np.testing.assert_allclose(got, via_se3, atol=1e-10)
  assert got[:, 2].min() >= -math.pi and got[:, 2].max() < math.pi
  # Exactly half a turn apart: [-pi, pi) gives -pi, the atan2 form keeps +pi.
  a, b = np.array([0.0, 0.0, math.pi / 2]), np.array([0.0, 0.0, -math.pi / 2])
  assert poses.relative_3dof(a, b)[2] == -math.pi
  assert poses.relative_3dof(a, b, wrap=poses.wrap_yaw_atan2)[2] == pytest.approx(math.pi)
  # The old spellings keep their wraps.
  np.testing.assert_array_equal(kitti_layout.relative_3dof(p_t, p_t1), got)
  assert kitti_layout.relative_3dof(a, b)[2] == -math.pi


def test_relative_then_chain_gives_back_the_trajectory():
  rng = np.random.default_rng(3)
  P = _random_trajectory(rng, 40)
  rel = poses.relative_from_absolute(P)
  assert rel.shape == (39, 4, 4)
  np.testing.assert_allclose(rel[7], np.linalg.inv(P[8]) @ P[7], atol=1e-12)
  chained = poses.chain_relative(rel)
  assert chained.shape == (40, 4, 4)
  np.testing.assert_array_equal(chained[0], np.eye(4))
  np.testing.assert_allclose(chained, poses.relative_to_first(P), atol=1e-9)
  # From the identity the round trip is exact up to rounding, and the other way round too.
  P0 = poses.relative_to_first(P)
  np.testing.assert_allclose(poses.chain_relative(poses.relative_from_absolute(P0)), P0, atol=1e-9)
  np.testing.assert_allclose(poses.relative_from_absolute(chained), rel, atol=1e-9)
  # 3-DoF: relative_3dof of planar poses, turned into SE(3) and chained, gives the planar path.
  p3 = poses.se3_to_3dof(P)
  rel3 = poses.se3_from_xyyaw(poses.relative_3dof(p3[:-1], p3[1:]))
  np.testing.assert_allclose(poses.chain_relative(rel3),
                             poses.relative_to_first(poses.se3_from_xyyaw(p3)), atol=1e-9)
  with pytest.raises(ValueError, match="chain_relative"):
    poses.chain_relative(np.eye(4))


def test_se3_inverse_is_the_matrix_inverse():
  rng = np.random.default_rng(4)
  P = _random_trajectory(rng, 6)
  inv = poses.se3_inverse(P)
  np.testing.assert_allclose(inv, np.linalg.inv(P), atol=1e-12)
  np.testing.assert_allclose(inv @ P, np.broadcast_to(np.eye(4), (6, 4, 4)), atol=1e-12)
  S = poses.se2_matrix(1.0, -2.0, 0.4)
  np.testing.assert_allclose(poses.se3_inverse(S) @ S, np.eye(3), atol=1e-15)
  with pytest.raises(ValueError, match="se3_inverse"):
    poses.se3_inverse(np.eye(5))


# ---------------------------------------------------------------------------------------------
# NumPy and jnp.


def _xp_cases(rng):
  p = np.column_stack([rng.uniform(-30, 30, (8, 2)), rng.uniform(-3.1, 3.1, 8)])
  q = p + rng.uniform(-2, 2, (8, 3))
  T = _random_trajectory(rng, 8)
  return [
      ("wrap_yaw", poses.wrap_yaw, (p[:, 2] * 3.0,)),
      ("wrap_yaw_atan2", poses.wrap_yaw_atan2, (p[:, 2] * 3.0,)),
      ("yaw_to_cossin", poses.yaw_to_cossin, (p[:, 2],)),
      ("cossin_to_yaw", poses.cossin_to_yaw, (p[:, :2],)),
      ("se2_matrix", poses.se2_matrix, (p[:, 0], p[:, 1], p[:, 2])),
      ("se3_from_3dof", poses.se3_from_3dof, (p[:, 0], p[:, 1], p[:, 2])),
      ("se3_from_xyyaw", poses.se3_from_xyyaw, (p,)),
      ("yaw_from_matrix", poses.yaw_from_matrix, (T,)),
      ("se3_to_3dof", poses.se3_to_3dof, (T,)),
      ("planar_se3", poses.planar_se3, (T,)),
      ("se3_inverse", poses.se3_inverse, (T,)),
      ("relative_pose", poses.relative_pose, (T[:-1], T[1:])),
      ("relative_3dof", poses.relative_3dof, (p, q)),
      ("relative_from_absolute", poses.relative_from_absolute, (T,)),
  ]


@pytest.mark.parametrize("use_jit", [False, True])
def test_numpy_and_jnp_agree(use_jit):
  for name, fn, args in _xp_cases(np.random.default_rng(5)):
    want = fn(*args)
    assert isinstance(want, np.ndarray) and want.dtype == np.float64, name
    f = jax.jit(fn) if use_jit else fn
    got = f(*[jnp.asarray(a, jnp.float32) for a in args])
    assert isinstance(got, jax.Array) and got.dtype == jnp.float32, name
    scale = max(1.0, float(np.abs(want).max()))
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-6 * scale, err_msg=name)
    # float32 NumPy stays float32 NumPy.
    got32 = fn(*[np.asarray(a, np.float32) for a in args])
    assert isinstance(got32, np.ndarray) and got32.dtype == np.float32, name
    np.testing.assert_allclose(got32, want, atol=2e-6 * scale, err_msg=name)


@pytest.mark.slow
def test_host_use_does_not_import_jax_or_tensorflow():
  code = ("import sys, numpy as np\n"
          "from bevodom_jax import poses\n"
          "from data_prep import kitti_layout as kl\n"
          "p = np.array([[0.0, 0.0, 0.1], [1.0, 0.5, 0.3]])\n"
          "kl.relative_3dof(p[0], p[1]); poses.chain_relative(poses.se3_from_xyyaw(p))\n"
          "poses.cam0_to_ego(np.eye(4)[None], np.zeros(3)); poses.wrap_yaw(3.5)\n"
          "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'tensorflow'))\n"
          "assert not bad, bad")
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                       timeout=120)
  assert res.returncode == 0, res.stdout + res.stderr
