"""bevodom_jax.geometry against the NumPy twin (bevodom_jax/reference/geometry.py) under jax.jit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevodom_jax import geometry
from bevodom_jax.reference import geometry as ref

# KITTI seq 00 `P2` (1241 x 376).
P2_KITTI_00 = np.array([[718.856, 0.0, 607.1928, 45.38225],
                        [0.0, 718.856, 185.2157, -0.1130887],
                        [0.0, 0.0, 1.0, 0.003779761]])
K_KITTI = np.array([[718.856, 0.0, 607.19], [0.0, 718.856, 185.22], [0.0, 0.0, 1.0]])
KITTI_HW = (376, 1241)


def _random_se3(rng, batch):
  """f64[batch, 4, 4] rigid transforms with random rotations (QR) and translations."""
  out = np.tile(np.eye(4), (batch, 1, 1))
  for b in range(batch):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
      q[:, 0] *= -1
    out[b, :3, :3] = q
    out[b, :3, 3] = rng.uniform(-5, 5, 3)
  return out


# ---------------------------------------------------------------------------------------------
# Intrinsics.


def test_intrinsics_from_projection_numpy_and_jnp():
  K_np, t_np = geometry.intrinsics_from_projection(P2_KITTI_00)
  expected_t = np.linalg.inv(P2_KITTI_00[:, :3]) @ P2_KITTI_00[:, 3]
  assert isinstance(K_np, np.ndarray) and K_np.dtype == np.float64
  np.testing.assert_array_equal(K_np, P2_KITTI_00[:, :3])
  np.testing.assert_allclose(t_np, expected_t, rtol=1e-12)
  # The cam2 offset is about 6 cm to the left of cam0 (x_cam2 = x_cam0 + 0.06).
  assert 0.05 < t_np[0] < 0.07
  K_j, t_j = jax.jit(geometry.intrinsics_from_projection)(jnp.asarray(P2_KITTI_00))
  assert K_j.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(t_j), expected_t, rtol=1e-4, atol=1e-7)


def test_intrinsics_from_projection_rejects_non_intrinsics():
  P = P2_KITTI_00.copy()
  P[2, 0] = 0.1
  with pytest.raises(ValueError, match="not an intrinsics matrix"):
    geometry.intrinsics_from_projection(P)
  with pytest.raises(ValueError, match=r"\[\.\.\., 3, 4\]"):
    geometry.intrinsics_from_projection(np.eye(3))


@pytest.mark.parametrize("dst_hw", [(384, 1216), (96, 320), (376, 1241)])
def test_resize_intrinsics_maps_pixel_centres(dst_hw):
  """A projected point's pixel follows u' = (u + 0.5) W'/W - 0.5 (pixel centres at integers)."""
  K_new = np.asarray(jax.jit(geometry.resize_intrinsics, static_argnums=(1, 2))(
      jnp.asarray(K_KITTI), KITTI_HW, dst_hw), np.float64)
  sx, sy = dst_hw[1] / KITTI_HW[1], dst_hw[0] / KITTI_HW[0]
  rng = np.random.default_rng(0)
  for point in rng.uniform([-10, -2, 3], [10, 2, 40], (20, 3)):
    u, v, _ = ref.projection(point, K_KITTI)
    u_new, v_new, _ = ref.projection(point, K_new)
    assert abs(u_new - ((u + 0.5) * sx - 0.5)) < 1e-3
    assert abs(v_new - ((v + 0.5) * sy - 0.5)) < 1e-3
  # The first and last pixel centres' outer edges map onto the new image's edges.
  assert abs(((-0.5 + 0.5) * sx - 0.5) - (-0.5)) < 1e-12


def test_resize_intrinsics_batched_numpy_round_trip():
  K = np.stack([K_KITTI, K_KITTI * np.array([[1.1], [0.9], [1.0]])])
  K_small = geometry.resize_intrinsics(K, KITTI_HW, (96, 320))
  assert isinstance(K_small, np.ndarray) and K_small.shape == (2, 3, 3)
  np.testing.assert_allclose(geometry.resize_intrinsics(K_small, (96, 320), KITTI_HW), K,
                             rtol=1e-12)
  np.testing.assert_allclose(K_small[:, 0, 0], K[:, 0, 0] * 320 / 1241, rtol=1e-12)
  np.testing.assert_allclose(K_small[:, 1, 2], (K[:, 1, 2] + 0.5) * 96 / 376 - 0.5, rtol=1e-12)


def test_crop_intrinsics_shifts_principal_point():
  K_crop = np.asarray(jax.jit(geometry.crop_intrinsics, static_argnums=(1, 2))(
      jnp.asarray(K_KITTI), 12.0, -4.0), np.float64)
  point = np.array([1.5, -0.7, 9.0])
  u, v, _ = ref.projection(point, K_KITTI)
  u_c, v_c, _ = ref.projection(point, K_crop)
  assert abs(u_c - (u - 12.0)) < 1e-3 and abs(v_c - (v + 4.0)) < 1e-3


# ---------------------------------------------------------------------------------------------
# Frustum and points.


@pytest.mark.parametrize("image_hw,stride", [((32, 64), 8), ((376, 1241), 16), ((30, 50), 4),
                                             ((5, 7), 1), ((17, 9), 16), ((32, 64), (2, 8)),
                                             ((96, 320), (4, 8))])
def test_frustum_matches_twin(image_hw, stride):
  bins = np.array([2.0, 2.5, 7.25])
  fn = jax.jit(geometry.frustum, static_argnums=(0, 1))
  got = np.asarray(fn(image_hw, stride, jnp.asarray(bins, jnp.float32)))
  want = ref.frustum(image_hw, stride, bins)
  rows, cols = (stride, stride) if isinstance(stride, int) else stride
  h, w = math.ceil(image_hw[0] / rows), math.ceil(image_hw[1] / cols)
  assert got.shape == want.shape == (3, h, w, 3)
  assert geometry.feature_hw(image_hw, stride) == (h, w)
  np.testing.assert_array_equal(got, want.astype(np.float32))  # exact: multiples of 0.5


def test_frustum_row_stride_hand_values():
  """Rows 2 px apart, columns 8 px apart: centres (8 j + 3.5, 2 i + 0.5)."""
  f = np.asarray(geometry.frustum((8, 16), (2, 8), np.array([3.0])))
  assert f.shape == (1, 4, 2, 3)
  np.testing.assert_array_equal(f[0, :, 0, 1], [0.5, 2.5, 4.5, 6.5])
  np.testing.assert_array_equal(f[0, 0, :, 0], [3.5, 11.5])
  with pytest.raises(ValueError, match="stride"):
    geometry.frustum((8, 16), (0, 8), np.array([3.0]))


def test_frustum_not_divisible_uses_ceil():
  f = np.asarray(geometry.frustum((376, 1241), 16, np.array([4.0])))
  assert f.shape == (1, 24, 78, 3)
  assert f[0, 0, 0, 0] == 7.5 and f[0, -1, -1, 0] == 16 * 77 + 7.5 and f[0, -1, 0, 1] == 375.5


@pytest.mark.parametrize("batched", [False, True])
def test_frustum_points_ego_matches_twin(batched):
  rng = np.random.default_rng(1)
  rays = np.asarray(geometry.frustum((48, 96), 8, np.array([2.0, 5.5, 31.0])))
  Ks = [K_KITTI * np.array([[0.08], [0.12], [1.0]]), K_KITTI * np.array([[0.07], [0.13], [1.0]])]
  Ks[1][0, 1] = 0.4  # skew
  Ts = [geometry.CAM_TO_EGO.astype(np.float64), _random_se3(rng, 1)[0]]
  fn = jax.jit(geometry.frustum_points_ego)
  if batched:
    got = np.asarray(fn(rays, np.stack(Ks), np.stack(Ts)))
    want = np.stack([ref.frustum_points_ego(rays, K, T) for K, T in zip(Ks, Ts)])
  else:
    got = np.asarray(fn(rays, Ks[0], Ts[0]))
    want = ref.frustum_points_ego(rays, Ks[0], Ts[0])
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)  # metres


def test_frustum_points_ego_exact_depth_on_axis():
  """x_ego = z_cam = d exactly for the KITTI rig (pinhole inverse in closed form)."""
  bins = np.arange(2.0, 58.0, 0.5)
  rays = geometry.frustum((384, 1216), 16, bins)
  points = np.asarray(jax.jit(geometry.frustum_points_ego)(rays, K_KITTI, geometry.CAM_TO_EGO))
  np.testing.assert_array_equal(points[..., 0], np.broadcast_to(bins[:, None, None],
                                                                points.shape[:3]))


def test_cam_to_ego_axes():
  C = geometry.CAM_TO_EGO
  np.testing.assert_array_equal(C[:3, :3] @ np.array([0, 0, 1]), [1, 0, 0])  # forward
  np.testing.assert_array_equal(C[:3, :3] @ np.array([1, 0, 0]), [0, -1, 0])  # right = -left
  np.testing.assert_array_equal(C[:3, :3] @ np.array([0, 1, 0]), [0, 0, -1])  # down = -up
  assert not C.flags.writeable


def test_kitti_point_round_trip_lands_in_expected_cell():
  """Ego point -> camera -> KITTI pixel + depth -> unproject -> ego -> BEV cell."""
  point_ego = np.array([12.3, -3.1, -1.2])
  point_cam = np.linalg.inv(geometry.CAM_TO_EGO.astype(np.float64)) @ np.append(point_ego, 1.0)
  np.testing.assert_allclose(point_cam[:3], [3.1, 1.2, 12.3])
  u, v, depth = ref.projection(point_cam[:3], K_KITTI)
  assert 0 <= u < 1241 and 0 <= v < 376  # visible: right of and below the principal point
  assert u > 607.19 and v > 185.22
  uvd = jnp.asarray([[[[u, v, depth]]]], jnp.float32)  # [1, 1, 1, 3]
  back = jax.jit(geometry.frustum_points_ego)(uvd, K_KITTI, geometry.CAM_TO_EGO)
  np.testing.assert_allclose(np.asarray(back)[0, 0, 0], point_ego, atol=1e-4)
  ix, iy, valid = jax.jit(geometry.bev_cell_index, static_argnums=(1, 2, 3))(
      back, (-51.2, -51.2), 0.8, (128, 128))
  # (12.3 + 51.2) / 0.8 = 79.375, (-3.1 + 51.2) / 0.8 = 60.125.
  assert (int(ix.ravel()[0]), int(iy.ravel()[0]), bool(valid.ravel()[0])) == (79, 60, True)


# ---------------------------------------------------------------------------------------------
# BEV cells.

_GRID_MIN, _CELL, _GRID = (-4.0, -3.0), 0.5, (16, 12)  # dyadic: borders exact in float32
_BELOW = float(np.nextafter(np.float32(-3.5), np.float32(-10)))
_ABOVE = float(np.nextafter(np.float32(-3.5), np.float32(10)))

# (x, y, ix, iy, valid): borders on both sides, negative coordinates (floor != trunc), grid edges.
_CELL_CASES = [
    (-3.5, -3.0, 1, 0, True),  # exactly on the border x = gx + 1 cell -> upper cell
    (_BELOW, -3.0, 0, 0, True),  # just below that border
    (_ABOVE, -2.75, 1, 0, True),
    (-4.0, -3.0, 0, 0, True),  # grid corner, inclusive
    (float(np.nextafter(np.float32(-4.0), np.float32(-10))), 0.0, -1, 6, False),
    (-4.3, 0.1, -1, 6, False),  # trunc would give 0 (inside); floor gives -1
    (0.1, -3.2, 8, -1, False),
    (0.0, 0.0, 8, 6, True),
    (3.999, 2.999, 15, 11, True),  # last cell
    (4.0, 0.0, 16, 6, False),  # upper edge, exclusive
    (0.0, 3.0, 8, 12, False),
    (-1000.0, 1e9, -1992, 2000000006, False),  # far away: indices stay ordered, never valid
]


@pytest.mark.parametrize("x,y,ix,iy,valid", _CELL_CASES)
def test_bev_cell_index_edges(x, y, ix, iy, valid):
  fn = jax.jit(geometry.bev_cell_index, static_argnums=(1, 2, 3))
  got_ix, got_iy, got_valid = fn(jnp.asarray([[x, y]], jnp.float32), _GRID_MIN, _CELL, _GRID)
  assert bool(got_valid[0]) == valid
  assert ref.cell_index(np.float32(x), np.float32(y), _GRID_MIN, _CELL, _GRID)[2] == valid
  if abs(ix) < 10_000:
    assert int(got_ix[0]) == ix
    assert ref.cell_index(np.float32(x), np.float32(y), _GRID_MIN, _CELL, _GRID)[0] == ix
  if abs(iy) < 10_000:
    assert int(got_iy[0]) == iy


def test_bev_cell_index_paper_grid_exact_on_borders():
  """Points exactly on a 0.8 m border go to the upper cell.

  Exact ties in float32 are the multiples of 4 m, e.g. the depth planes 4, 8, ... m (x_ego = d);
  other multiples of 0.8 are not representable, so they are near-ties (either side is right).
  """
  xs = np.concatenate([np.arange(-48.0, 52.0, 4.0), np.arange(2.0, 58.0, 0.5),
                       [-51.2, 51.2]]).astype(np.float32)
  xy = np.stack([xs, xs], -1)
  ix, iy, valid = jax.jit(geometry.bev_cell_index, static_argnums=(1, 2, 3))(
      xy, (-51.2, -51.2), 0.8, (128, 128))
  want = [ref.cell_index(x, x, (-51.2, -51.2), 0.8, (128, 128)) for x in xs.tolist()]
  np.testing.assert_array_equal(np.asarray(ix), [w[0] for w in want])
  np.testing.assert_array_equal(np.asarray(iy), [w[1] for w in want])
  np.testing.assert_array_equal(np.asarray(valid), [w[2] for w in want])
  # The depth planes at multiples of 4 m are exact ties: cell 64 + 5 k.
  for depth in (4.0, 8.0, 16.0, 20.0, 48.0):
    assert int(np.asarray(ix)[list(xs).index(np.float32(depth))]) == 64 + round(depth / 0.8)


def test_bev_cell_index_random_matches_twin():
  rng = np.random.default_rng(2)
  xy = rng.uniform(-6, 6, (2000, 2)).astype(np.float32)
  ix, iy, valid = jax.jit(geometry.bev_cell_index, static_argnums=(1, 2, 3))(
      xy, (-4.1, -2.9), 0.3, (30, 17))
  for n in range(0, 2000, 7):
    gap = min(ref.border_distance(*xy[n].tolist(), (-4.1, -2.9), 0.3))
    if gap < 1e-5:  # within float32 rounding of a border: either side is right
      continue
    want = ref.cell_index(*xy[n].tolist(), (-4.1, -2.9), 0.3, (30, 17))
    assert (bool(valid[n]), int(ix[n]) if want[2] else None, int(iy[n]) if want[2] else None) == (
        want[2], want[0] if want[2] else None, want[1] if want[2] else None)


# ---------------------------------------------------------------------------------------------
# SE(2) / SE(3).


def test_se2_se3_match_twin_and_yaw_round_trips():
  rng = np.random.default_rng(3)
  x, y, yaw = rng.uniform(-5, 5, 7), rng.uniform(-5, 5, 7), rng.uniform(-3.1, 3.1, 7)
  se2 = np.asarray(jax.jit(geometry.se2_matrix)(x, y, yaw))
  se3 = np.asarray(jax.jit(geometry.se3_from_3dof)(x, y, yaw))
  assert se2.shape == (7, 3, 3) and se3.shape == (7, 4, 4)
  for n in range(7):
    np.testing.assert_allclose(se2[n], ref.se2_matrix(x[n], y[n], yaw[n]), atol=1e-6)
    np.testing.assert_allclose(se3[n], ref.se3_from_3dof(x[n], y[n], yaw[n]), atol=1e-6)
  np.testing.assert_allclose(np.asarray(jax.jit(geometry.yaw_from_matrix)(se3)), yaw, atol=1e-6)
  np.testing.assert_allclose(np.asarray(geometry.yaw_from_matrix(jnp.asarray(se2))), yaw, atol=1e-6)
  np.testing.assert_allclose(np.asarray(geometry.se3_to_3dof(jnp.asarray(se3))),
                             np.stack([x, y, yaw], -1), atol=1e-6)
  cossin = np.asarray(jax.jit(geometry.yaw_to_cossin)(yaw))
  np.testing.assert_allclose(cossin, np.stack([np.cos(yaw), np.sin(yaw)], -1), atol=1e-6)
  np.testing.assert_allclose(np.asarray(jax.jit(geometry.cossin_to_yaw)(3.0 * cossin)), yaw,
                             atol=1e-6)
  # NumPy in: NumPy out, float64 kept.
  se3_np = geometry.se3_from_3dof(x, y, yaw)
  assert isinstance(se3_np, np.ndarray) and se3_np.dtype == np.float64
  np.testing.assert_allclose(geometry.yaw_from_matrix(se3_np), yaw, rtol=1e-12)


def test_yaw_wrap():
  got = np.asarray(geometry.yaw_wrap(jnp.asarray([math.pi, -math.pi, 3 * math.pi / 2, 0.1])))
  np.testing.assert_allclose(got, [-math.pi, -math.pi, -math.pi / 2, 0.1], atol=1e-6)


@pytest.mark.parametrize("use_jit", [False, True])
def test_se3_inverse_and_relative_pose(use_jit):
  rng = np.random.default_rng(4)
  E_t, E_t1 = _random_se3(rng, 5), _random_se3(rng, 5)
  inverse = jax.jit(geometry.se3_inverse) if use_jit else geometry.se3_inverse
  relative = jax.jit(geometry.relative_pose) if use_jit else geometry.relative_pose
  args = (jnp.asarray(E_t, jnp.float32), jnp.asarray(E_t1, jnp.float32))
  inv = np.asarray(inverse(args[0]))
  np.testing.assert_allclose(inv @ E_t, np.tile(np.eye(4), (5, 1, 1)), atol=1e-5)
  rel = np.asarray(relative(*args))
  for n in range(5):
    np.testing.assert_allclose(rel[n], ref.relative_pose(E_t[n], E_t1[n]), atol=1e-4)
  # Semantics: T_{t+1<-t} maps a point given in frame t to the same world point in frame t+1.
  point_t = np.array([1.0, 2.0, 3.0, 1.0])
  world = E_t[0] @ point_t
  np.testing.assert_allclose(rel[0] @ point_t, np.linalg.inv(E_t1[0]) @ world, atol=1e-4)
  # SE(2) and the NumPy path (float64).
  se2 = geometry.se2_matrix(np.array([1.0, -2.0]), np.array([0.5, 3.0]), np.array([0.3, -2.0]))
  np.testing.assert_allclose(geometry.se3_inverse(se2) @ se2, np.tile(np.eye(3), (2, 1, 1)),
                             atol=1e-12)
  np.testing.assert_allclose(geometry.relative_pose(E_t, E_t1),
                             np.stack([ref.relative_pose(a, b) for a, b in zip(E_t, E_t1)]),
                             atol=1e-10)


def test_relative_pose_forward_motion_3dof():
  """Driving 2 m forward and turning left 0.1 rad: a static point ahead comes 2 m nearer."""
  E_t = geometry.se3_from_3dof(10.0, 5.0, 0.7)
  E_t1 = E_t @ geometry.se3_from_3dof(2.0, 0.0, 0.1)
  rel = geometry.relative_pose(E_t, E_t1)
  np.testing.assert_allclose(geometry.se3_to_3dof(geometry.se3_inverse(rel)), [2.0, 0.0, 0.1],
                             atol=1e-12)
  point_t1 = rel @ np.array([5.0, 0.0, 0.0, 1.0])  # 5 m ahead at t
  np.testing.assert_allclose(point_t1[:2], [3.0 * math.cos(0.1), -3.0 * math.sin(0.1)],
                             atol=1e-12)


def test_bad_shapes_raise_clear_errors():
  with pytest.raises(ValueError, match=r"resize_intrinsics: expected an array \[\.\.\., 3, 3\]"):
    geometry.resize_intrinsics(np.eye(4), (1, 1), (2, 2))
  with pytest.raises(ValueError, match="frustum_points_ego"):
    geometry.frustum_points_ego(np.zeros((1, 1, 1, 3)), np.stack([K_KITTI] * 2), geometry.CAM_TO_EGO)
  with pytest.raises(ValueError, match="depth_bins must be"):
    geometry.frustum((8, 8), 4, np.zeros((2, 2)))
  with pytest.raises(ValueError, match="se3_inverse"):
    geometry.se3_inverse(np.eye(5))
