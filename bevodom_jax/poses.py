"""Poses and frames in one place: the camera -> ego rig, yaw, SE(2)/SE(3), relative motion, chaining.

Conventions (DESIGN.md):
- KITTI camera frame: x right, y down, z forward. Ego / BEV frame: x forward, y left, z up, origin
  at the camera-2 centre. `CAM_TO_EGO` maps camera points into the ego frame.
- Yaw is counter-clockwise about z (a left turn is positive); a 4x4 pose's yaw is the ZYX-Euler
  yaw atan2(R[1, 0], R[0, 0]); "3-DoF" is (x, y, yaw) on the ground plane.
- Absolute poses `E_t` map frame-t points into the world. The relative motion of a pair is
  `T_{t+1<-t} = inv(E_{t+1}) @ E_t` (maps points of frame t into frame t+1), so driving 1 m
  forward gives a target translation of x = -1; `chain_relative` inverts this:
  `P_{k+1} = P_k @ inv(T_{k+1<-k})`.

Array types: functions marked "(xp)" take NumPy or jnp. NumPy arrays / NumPy scalars / Python
numbers give NumPy results at the input's precision (float64 stays float64, anything else becomes
float32); anything else (a jax.Array, a list) gives float32 jnp. The trajectory helpers
(`chain_relative`, `relative_to_first`, `cam_to_ego_frame`, `ego_to_cam_frame`, `cam0_to_ego`,
`ego_to_cam0`) are host-side NumPy float64 only. JAX is imported only when a jnp result is asked
for, so host tools (data_prep) that use this module stay JAX-free; no TensorFlow here.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

# Maps KITTI camera points (x right, y down, z forward) into the ego frame (x forward, y left,
# z up): x_ego = z_cam, y_ego = -x_cam, z_ego = -y_cam; zero translation (origin at the camera).
CAM_TO_EGO = np.array([[0.0, 0.0, 1.0, 0.0],
                       [-1.0, 0.0, 0.0, 0.0],
                       [0.0, -1.0, 0.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]], dtype=np.float64)
CAM_TO_EGO.setflags(write=False)


# ---------------------------------------------------------------------------------------------
# NumPy / jnp dispatch (shared with `bevodom_jax.geometry`).


def _is_numpy(*arrays: Any) -> bool:
  """True when every argument is host data (NumPy array/scalar or Python number), none a jax.Array."""
  return all(isinstance(a, (np.ndarray, np.generic, int, float)) for a in arrays)


def _xp_cast(*arrays: Any):
  """(module, arrays cast) for the NumPy path (float64 kept) or the jnp path (float32)."""
  if _is_numpy(*arrays):
    dtype = np.result_type(*[np.asarray(a).dtype for a in arrays], np.float32)
    dtype = np.float64 if dtype == np.float64 else np.float32
    return np, [np.asarray(a, dtype) for a in arrays]
  import jax.numpy as jnp

  return jnp, [jnp.asarray(a, jnp.float32) for a in arrays]


def _matmul(xp, a, b):
  """a @ b; on the jnp path at HIGHEST precision (GPU float32 matmuls may otherwise use TF32)."""
  if xp is np:
    return np.matmul(a, b)
  import jax

  return xp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def _check_trailing(name: str, x: Any, shape: tuple[int, ...]) -> None:
  if x.ndim < len(shape) or tuple(x.shape[-len(shape):]) != shape:
    raise ValueError(f"poses.{name}: expected an array [..., {', '.join(map(str, shape))}], "
                     f"got shape {tuple(x.shape)}")


def _host_poses(poses: Any, name: str) -> np.ndarray:
  poses = np.asarray(poses, np.float64)
  _check_trailing(name, poses, (4, 4))
  return poses


def _check_cam_to_ego(cam_to_ego: Any) -> np.ndarray:
  cam_to_ego = np.asarray(cam_to_ego, dtype=np.float64)
  if cam_to_ego.shape != (4, 4):
    raise ValueError(f"cam_to_ego: expected f64[4, 4], got {cam_to_ego.shape}")
  return cam_to_ego


def _offset_transform(cam2_offset: Any) -> np.ndarray:
  """[I | t2] f64[4, 4]."""
  offset = np.asarray(cam2_offset, dtype=np.float64).reshape(-1)
  if offset.shape != (3,):
    raise ValueError(f"cam2_offset: expected f64[3] (t2 = inv(K) P2[:, 3]), got {offset.shape}")
  shift = np.eye(4)
  shift[:3, 3] = offset
  return shift


# ---------------------------------------------------------------------------------------------
# Yaw.


def wrap_yaw(yaw: Any):
  """(xp) Angles wrapped to [-pi, pi) by floor modulo: pi -> -pi, -pi -> -pi."""
  xp, (yaw,) = _xp_cast(yaw)
  return (yaw + math.pi) % (2 * math.pi) - math.pi


def wrap_yaw_atan2(yaw: Any):
  """(xp) atan2(sin yaw, cos yaw): angles in [-pi, pi], pi stays pi and -pi stays -pi.

  The wrap of the input pipeline's `rel_3dof` targets (its TF graph uses tf.atan2 the same way);
  within rounding of `wrap_yaw` except at +-pi.
  """
  xp, (yaw,) = _xp_cast(yaw)
  return xp.arctan2(xp.sin(yaw), xp.cos(yaw))


def yaw_to_cossin(yaw: Any):
  """(xp) f[..., 2] = (cos yaw, sin yaw)."""
  xp, (yaw,) = _xp_cast(yaw)
  return xp.stack([xp.cos(yaw), xp.sin(yaw)], -1)


def cossin_to_yaw(cossin: Any):
  """(xp) Yaw f[...] = atan2(sin, cos) of f[..., 2] (need not be unit length), in [-pi, pi]."""
  xp, (cossin,) = _xp_cast(cossin)
  return xp.arctan2(cossin[..., 1], cossin[..., 0])


# ---------------------------------------------------------------------------------------------
# Left-right mirroring (the training augmentation `data.mirror_prob` and the evaluation's
# `eval.mirror_average`; DESIGN.md deviations 18 and 19).

# The world mirrored about the ego x-z plane: ego y -> -y; in camera axes x -> -x. Both have
# det -1, so MIRROR_EGO @ cam_to_ego @ MIRROR_CAM is again a rigid transform.
MIRROR_EGO = np.diag([1.0, -1.0, 1.0, 1.0])
MIRROR_CAM = np.diag([-1.0, 1.0, 1.0, 1.0])
MIRROR_EGO.setflags(write=False)
MIRROR_CAM.setflags(write=False)
# (x, y, yaw) of a motion in the mirrored world: M T M = (x, -y, -yaw).
MIRROR_3DOF = np.array([1.0, -1.0, -1.0])
MIRROR_3DOF.setflags(write=False)


def mirror_rig(K: Any, cam_to_ego: Any, width: int) -> tuple[np.ndarray, np.ndarray]:
  """(K', cam_to_ego') f64[..., 3, 3], f64[..., 4, 4] of the left-right flipped image.

  Pixel u -> width - 1 - u (pixel centres) is exactly the image of the mirrored world through
  K' = K with cx' = width - 1 - cx and the skew negated, and cam_to_ego' = M_e cam_to_ego M_c.
  Host-side NumPy; the input pipeline's TF twin is `input_pipeline._mirror_example`.
  """
  K = np.array(K, np.float64)
  K[..., 0, 1] = -K[..., 0, 1]
  K[..., 0, 2] = width - 1.0 - K[..., 0, 2]
  return K, MIRROR_EGO @ np.asarray(cam_to_ego, np.float64) @ MIRROR_CAM


def mirror_average(xyyaw: Any, xyyaw_of_mirrored: Any):
  """(xp) f[..., 3]: the mean of a motion estimate and the un-mirrored estimate of the mirrored
  input, (x, y) averaged and yaw = the angle of the summed unit vectors.

  The result is exactly mirror-equivariant: swapping the two views gives its mirror image.
  """
  xp, (a, b) = _xp_cast(xyyaw, xyyaw_of_mirrored)
  x = 0.5 * (a[..., 0] + b[..., 0])
  y = 0.5 * (a[..., 1] - b[..., 1])
  yaw = xp.arctan2(xp.sin(a[..., 2]) - xp.sin(b[..., 2]), xp.cos(a[..., 2]) + xp.cos(b[..., 2]))
  return xp.stack([x, y, yaw], -1)


# ---------------------------------------------------------------------------------------------
# SE(2) / 3-DoF <-> SE(3).


def se2_matrix(x: Any, y: Any, yaw: Any):
  """(xp) f[..., 3, 3] = [[cos, -sin, x], [sin, cos, y], [0, 0, 1]] (broadcasting x, y, yaw)."""
  xp, (x, y, yaw) = _xp_cast(x, y, yaw)
  x, y, yaw = xp.broadcast_arrays(x, y, yaw)
  c, s = xp.cos(yaw), xp.sin(yaw)
  zero, one = xp.zeros_like(x), xp.ones_like(x)
  rows = [xp.stack([c, -s, x], -1), xp.stack([s, c, y], -1), xp.stack([zero, zero, one], -1)]
  return xp.stack(rows, -2)


def se3_from_3dof(x: Any, y: Any, yaw: Any):
  """(xp) f[..., 4, 4]: rotation yaw about z, translation (x, y, 0) (broadcasting x, y, yaw)."""
  xp, (x, y, yaw) = _xp_cast(x, y, yaw)
  x, y, yaw = xp.broadcast_arrays(x, y, yaw)
  c, s = xp.cos(yaw), xp.sin(yaw)
  zero, one = xp.zeros_like(x), xp.ones_like(x)
  rows = [xp.stack([c, -s, zero, x], -1), xp.stack([s, c, zero, y], -1),
          xp.stack([zero, zero, one, zero], -1), xp.stack([zero, zero, zero, one], -1)]
  return xp.stack(rows, -2)


def se3_from_xyyaw(xyyaw: Any):
  """(xp) f[..., 4, 4] from f[..., 3] (x, y, yaw); `se3_from_3dof` of the three columns."""
  xp, (xyyaw,) = _xp_cast(xyyaw)
  _check_trailing("se3_from_xyyaw", xyyaw, (3,))
  return se3_from_3dof(xyyaw[..., 0], xyyaw[..., 1], xyyaw[..., 2])


def yaw_from_matrix(T: Any):
  """(xp) Yaw f[...] of an SE(2) [..., 3, 3] or SE(3) [..., 4, 4] (or rotation) matrix.

  atan2(R[1, 0], R[0, 0]): the ZYX-Euler yaw, in [-pi, pi].
  """
  xp, (T,) = _xp_cast(T)
  return xp.arctan2(T[..., 1, 0], T[..., 0, 0])


def se3_to_3dof(T: Any):
  """(xp) f[..., 3] (x, y, yaw) of T [..., 4, 4] projected to the ground plane.

  Keeps the translation's x, y and the ZYX-Euler yaw; roll, pitch and z are dropped. The pose
  must be in a z-up frame (ego axes).
  """
  xp, (T,) = _xp_cast(T)
  _check_trailing("se3_to_3dof", T, (4, 4))
  return xp.stack([T[..., 0, 3], T[..., 1, 3], xp.arctan2(T[..., 1, 0], T[..., 0, 0])], -1)


def planar_se3(T: Any):
  """(xp) T [..., 4, 4] projected to the ground plane, as f[..., 4, 4] (roll, pitch, z = 0).

  `se3_from_xyyaw(se3_to_3dof(T))`: the authors' 3-DoF ground truth (docs/reference.md §1.2).
  """
  return se3_from_xyyaw(se3_to_3dof(T))


# ---------------------------------------------------------------------------------------------
# Inverse and relative motion.


def se3_inverse(T: Any):
  """(xp) Rigid inverse [R^T, -R^T t] of homogeneous T [..., n, n] (n = 4 SE(3), 3 SE(2))."""
  xp, (T,) = _xp_cast(T)
  n = T.shape[-1]
  if T.ndim < 2 or T.shape[-2] != n or n not in (3, 4):
    raise ValueError(f"poses.se3_inverse: expected [..., 4, 4] or [..., 3, 3], got {T.shape}")
  rot_t = xp.swapaxes(T[..., : n - 1, : n - 1], -1, -2)
  if xp is np:
    new_trans = -np.einsum("...ij,...j->...i", rot_t, T[..., : n - 1, n - 1])[..., None]
  else:
    new_trans = -_matmul(xp, rot_t, T[..., : n - 1, n - 1:])
  top = xp.concatenate([rot_t, new_trans], -1)
  bottom = xp.broadcast_to(xp.eye(n, dtype=T.dtype)[n - 1:], T.shape[:-2] + (1, n))
  return xp.concatenate([top, bottom], -2)


def relative_pose(E_t: Any, E_t1: Any, *, rigid: bool = True):
  """(xp) T_{t+1<-t} = inv(E_{t+1}) @ E_t: maps points of frame t into frame t+1.

  E_t, E_t1: poses in the world, f[..., 4, 4] (or SE(2) [..., 3, 3]), broadcast against each
  other. `rigid=False` uses the general matrix inverse instead of the closed-form rigid one (for
  poses that are only nearly rigid, e.g. read from text files).
  """
  xp, (E_t, E_t1) = _xp_cast(E_t, E_t1)
  inv = se3_inverse(E_t1) if rigid else xp.linalg.inv(E_t1)
  return _matmul(xp, inv, E_t)


def relative_3dof(p_t: Any, p_t1: Any, *, wrap: Callable[[Any], Any] = wrap_yaw):
  """(xp) f[..., 3] (x, y, yaw) of T_{t+1<-t} between planar poses f[..., 3] (x, y, yaw).

  (x, y) = R(-yaw_{t+1}) (t_t - t_{t+1}), yaw = wrap(yaw_t - yaw_{t+1}); equal to
  `se3_to_3dof(relative_pose(se3_from_xyyaw(p_t), se3_from_xyyaw(p_t1)))` up to rounding.
  `wrap`: `wrap_yaw` ([-pi, pi)) or `wrap_yaw_atan2` (what the input pipeline uses).
  """
  xp, (p_t, p_t1) = _xp_cast(p_t, p_t1)
  dx = p_t[..., 0] - p_t1[..., 0]
  dy = p_t[..., 1] - p_t1[..., 1]
  c, s = xp.cos(p_t1[..., 2]), xp.sin(p_t1[..., 2])
  return xp.stack([c * dx + s * dy, -s * dx + c * dy, wrap(p_t[..., 2] - p_t1[..., 2])], -1)


def relative_from_absolute(poses: Any):
  """(xp) f[N, 4, 4] absolute -> f[N-1, 4, 4] consecutive T_{k+1<-k} = inv(P_{k+1}) @ P_k."""
  xp, (poses,) = _xp_cast(poses)
  return relative_pose(poses[:-1], poses[1:])


def chain_relative(rel: Any) -> np.ndarray:
  """Absolute poses f64[M+1, 4, 4] from relative ones f64[M, 4, 4], identity first.

  `rel[k] = T_{k+1<-k}`; `P_0 = I` and `P_{k+1} = P_k @ inv(T_{k+1<-k})` (docs/reference.md §7, the
  geometrically
  correct order). The general matrix inverse is used, so slightly non-rigid inputs are fine.
  Inverse of `relative_from_absolute` for a trajectory that starts at the identity.
  """
  rel = np.asarray(rel, np.float64)
  if rel.ndim != 3 or rel.shape[1:] != (4, 4):
    raise ValueError(f"poses.chain_relative: expected f64[M, 4, 4], got shape {rel.shape}")
  poses = np.empty((rel.shape[0] + 1, 4, 4))
  poses[0] = np.eye(4)
  rel_inv = np.linalg.inv(rel)
  for k in range(rel.shape[0]):
    poses[k + 1] = poses[k] @ rel_inv[k]
  return poses


def as_trajectory(poses: Any, name: str) -> np.ndarray:
  """`poses` as f64[N, 4, 4], finite; ValueError naming `name` otherwise (host-side callers)."""
  poses = np.asarray(poses, dtype=np.float64)
  if poses.ndim != 3 or poses.shape[1:] != (4, 4):
    raise ValueError(f"{name}: expected f64[N, 4, 4] poses, got shape {poses.shape}")
  if not np.all(np.isfinite(poses)):
    raise ValueError(f"{name}: poses contain NaN or inf")
  return poses


def relative_to_first(poses: Any) -> np.ndarray:
  """f64[N, 4, 4] `inv(P_0) @ P_i`: the trajectory re-expressed so that it starts at identity."""
  poses = _host_poses(poses, "relative_to_first")
  return np.linalg.inv(poses[0]) @ poses


# ---------------------------------------------------------------------------------------------
# Camera <-> ego frames (host, float64).


def cam_to_ego_frame(T_cam: Any, cam_to_ego: Any = CAM_TO_EGO) -> np.ndarray:
  """f64[..., 4, 4] `C @ T @ inv(C)`: a pose or motion in camera axes, expressed in ego axes.

  C = cam_to_ego. For the KITTI rig (camera at the ego origin) this only relabels the axes.
  """
  conj = _check_cam_to_ego(cam_to_ego)
  return conj @ _host_poses(T_cam, "cam_to_ego_frame") @ np.linalg.inv(conj)


def ego_to_cam_frame(T_ego: Any, cam_to_ego: Any = CAM_TO_EGO) -> np.ndarray:
  """f64[..., 4, 4] `inv(C) @ T @ C`, the inverse of `cam_to_ego_frame`."""
  conj = _check_cam_to_ego(cam_to_ego)
  return np.linalg.inv(conj) @ _host_poses(T_ego, "ego_to_cam_frame") @ conj


def cam0_to_ego(poses_cam0: Any, cam2_offset: Any, cam_to_ego: Any = CAM_TO_EGO) -> np.ndarray:
  """Ego poses f64[..., 4, 4] `E = C @ P0 @ [I | -t2] @ inv(C)` from KITTI camera-0 poses.

  `P2 = K [I | t2]`, so X_cam2 = X_cam0 + t2 and the camera-2 pose is `P0 @ [I | -t2]`; the
  ego origin is the camera-2 centre. cam2_offset: t2 f64[3] = inv(K) @ P2[:, 3].
  """
  poses_cam0 = _host_poses(poses_cam0, "cam0_to_ego")
  conj = _check_cam_to_ego(cam_to_ego)
  to_cam2 = np.linalg.inv(_offset_transform(cam2_offset))  # [I | -t2]
  return conj @ poses_cam0 @ to_cam2 @ np.linalg.inv(conj)


def ego_to_cam0(ego_poses: Any, cam2_offset: Any, cam_to_ego: Any = CAM_TO_EGO) -> np.ndarray:
  """Camera-0 poses f64[..., 4, 4] `P0 = inv(C) @ E @ C @ [I | t2]`, the inverse of `cam0_to_ego`.

  In the ego poses' world; `relative_to_first` of the result gives a KITTI poses file's frame.
  """
  ego_poses = _host_poses(ego_poses, "ego_to_cam0")
  conj = _check_cam_to_ego(cam_to_ego)
  return np.linalg.inv(conj) @ ego_poses @ conj @ _offset_transform(cam2_offset)
