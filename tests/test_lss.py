"""bevodom_jax.lss against the NumPy twin (bevodom_jax/reference/lss.py) under jax.jit."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from bevodom_jax import config as config_lib
from bevodom_jax import geometry, lss
from bevodom_jax.reference import lss as ref
from experiments.configs import kitti as kitti_presets

from _lss_testlib import (K_KITTI, KITTI_HW, SMALL as _SMALL, SMALL_HW as _SMALL_HW,
                          SMALL_STRIDE as _SMALL_STRIDE, small_cameras as _small_cameras)

# Dyadic grid: every border below is exact in float32.
_POOL = dict(grid_min=(-4.0, -3.0), cell_size=0.5, grid_shape=(16, 12), z_range=(-1.0, 2.0))


def _pool_jit(points, features, **kw):
  return jax.jit(functools.partial(lss.voxel_pool, **kw))(points, features)


def _nudge(value, direction):
  return float(np.nextafter(np.float32(value), np.float32(direction)))


# ---------------------------------------------------------------------------------------------
# depth bins, voxel_pool.


def test_depth_bins_match_twin_and_paper():
  cfg = config_lib.LSSConfig()
  bins = np.asarray(jax.jit(lss.depth_bins, static_argnums=0)(cfg))
  assert bins.shape == (112,) and bins.dtype == np.float32
  np.testing.assert_allclose(bins, ref.depth_bins(cfg), rtol=0, atol=1e-6)
  assert bins[0] == 2.0 and bins[-1] == 57.5
  with pytest.raises(ValueError, match="no depth bins"):
    lss.depth_bins(dataclasses.replace(cfg, depth_max_m=2.0))


def test_log_depth_bins_match_twin_and_hand_values():
  cfg = dataclasses.replace(config_lib.LSSConfig(), depth_spacing="log", depth_min_m=2.0,
                            depth_max_m=32.0, depth_log_bins=5)
  bins = np.asarray(jax.jit(lss.depth_bins, static_argnums=0)(cfg))
  assert cfg.num_depth_bins == 5
  np.testing.assert_allclose(bins, [2.0, 4.0, 8.0, 16.0, 32.0], rtol=1e-6)  # ratio 2 per bin
  np.testing.assert_allclose(bins, ref.depth_bins(cfg), rtol=1e-6)
  for bad in (dict(depth_log_bins=1), dict(depth_min_m=0.0), dict(depth_spacing="cubic")):
    with pytest.raises(ValueError, match="depth_log_bins|depth_spacing"):
      lss.depth_bins(dataclasses.replace(cfg, **bad))


def test_voxel_pool_edges_match_twin_and_hand_values():
  # (x, y, z, expected cell or None): borders on both sides, negative coordinates where floor
  # differs from trunc, z at its bounds.
  cases = [
      (-3.5, -3.0, 0.0, (1, 0)),  # exactly on the border x = -3.5 -> upper cell
      (_nudge(-3.5, -10), -3.0, 0.0, (0, 0)),  # just below it
      (-4.0, -3.0, 0.0, (0, 0)),  # grid corner (inclusive)
      (_nudge(-4.0, -10), 0.0, 0.0, None),  # just outside the low x edge
      (-4.3, 0.2, 0.0, None),  # floor -> -1 (trunc would keep it in cell 0)
      (0.2, -3.4, 0.0, None),
      (3.9999, 2.9999, 0.0, (15, 11)),  # last cell, 1e-4 m inside (1 ulp is within rounding)
      (4.0, 0.0, 0.0, None),  # high x edge (exclusive)
      (0.0, 3.0, 0.0, None),
      (1.25, 1.25, -1.0, (10, 8)),  # z == z_min: kept
      (1.25, 1.25, _nudge(-1.0, -10), None),  # z just below z_min
      (1.25, 1.25, 2.0, None),  # z == z_max: dropped
      (1.25, 1.25, _nudge(2.0, -10), (10, 8)),
      (1.3, 1.4, 0.5, (10, 8)),  # same cell again: features add up
  ]
  points = np.array([c[:3] for c in cases], np.float32)
  rng = np.random.default_rng(0)
  features = rng.standard_normal((len(cases), 3)).astype(np.float32)
  got = np.asarray(_pool_jit(points, features, **_POOL))
  want = ref.voxel_pool(points, features, **_POOL)
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
  hand = np.zeros((16, 12, 3))
  for (x, y, z, cell), f in zip(cases, features):
    if cell is not None:
      hand[cell] += f
  np.testing.assert_allclose(got, hand, rtol=1e-6, atol=1e-6)
  assert np.count_nonzero(np.abs(got).sum(-1)) == 4  # every other cell stays exactly 0


@pytest.mark.parametrize("num_points,channels", [(1, 1), (37, 4), (600, 8)])
def test_voxel_pool_random_matches_twin(num_points, channels):
  rng = np.random.default_rng(num_points)
  # Spread beyond the grid on every side, including z outside the range.
  points = rng.uniform([-6, -5, -2], [6, 5, 3], (num_points, 3)).astype(np.float32)
  features = rng.standard_normal((num_points, channels)).astype(np.float32)
  got = np.asarray(_pool_jit(points, features, **_POOL))
  np.testing.assert_allclose(got, ref.voxel_pool(points, features, **_POOL), rtol=1e-5, atol=1e-5)


def test_voxel_pool_all_points_outside_gives_zeros():
  points = np.array([[100.0, 0.0, 0.0], [0.0, 0.0, 5.0], [np.nan, 0.0, 0.0]], np.float32)
  got = np.asarray(_pool_jit(points, np.ones((3, 2), np.float32), **_POOL))
  assert got.shape == (16, 12, 2) and not got.any()


def test_voxel_pool_gradient():
  rng = np.random.default_rng(1)
  points = rng.uniform([-5, -4, -1.5], [5, 4, 2.5], (30, 3)).astype(np.float32)
  features = rng.standard_normal((30, 2)).astype(np.float32)
  fn = jax.jit(lambda f: lss.voxel_pool(points, f, **_POOL))
  check_grads(fn, (features,), order=1, modes=("rev",), atol=1e-2, rtol=1e-2)


def test_voxel_pool_bad_shapes():
  with pytest.raises(ValueError, match=r"points f32\[N, 3\]"):
    lss.voxel_pool(np.zeros((4, 2)), np.zeros((4, 1)), **_POOL)
  with pytest.raises(ValueError, match=r"features \[N=4, C\]"):
    lss.voxel_pool(np.zeros((4, 3)), np.zeros((5, 1)), **_POOL)


# ---------------------------------------------------------------------------------------------
# lift_splat.

def _inputs(rng, batch, h, w, depths, channels):
  logits = rng.standard_normal((batch, h, w, depths)).astype(np.float32)
  probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
  context = rng.standard_normal((batch, h, w, channels)).astype(np.float32)
  return probs.astype(np.float32), context


def _lift_splat_jit(lss_cfg, image_hw, stride, halo):
  return jax.jit(functools.partial(lss.lift_splat, image_hw=image_hw, stride=stride,
                                   lss_cfg=lss_cfg, halo=halo))


@pytest.mark.parametrize("halo", [0, 2])
@pytest.mark.parametrize("splat", ["matmul", "segment_sum"])
def test_lift_splat_small_matches_twin(splat, halo):
  cfg = dataclasses.replace(_SMALL, splat=splat)
  K, cam_to_ego = _small_cameras()
  rng = np.random.default_rng(2)
  probs, context = _inputs(rng, 2, 4, 8, cfg.num_depth_bins, 3)
  got = np.asarray(_lift_splat_jit(cfg, _SMALL_HW, _SMALL_STRIDE, halo)(probs, context, K,
                                                                        cam_to_ego))
  want, closest = ref.lift_splat(probs, context, K, cam_to_ego, _SMALL_HW, _SMALL_STRIDE, cfg,
                                 halo)
  assert closest > 1e-4  # no point within float32 rounding of a border (ties are unspecified)
  assert got.shape == (2, 8 + 2 * halo, 8 + 2 * halo, 3)
  assert np.count_nonzero(np.abs(want).sum(-1)) > 20  # the test sees real content
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  if halo:
    assert not got[:, -halo:].any()  # window rows beyond the full grid (x cells 16, 17)


@pytest.mark.parametrize("splat", ["columns", "segment_sum"])
def test_lift_splat_row_stride_matches_twin(splat):
  """A finer row stride (the compact encoder's sub-row lift): (2, 4) on the small camera."""
  cfg = dataclasses.replace(_SMALL, splat=splat)
  K, cam_to_ego = _small_cameras()
  stride = (_SMALL_STRIDE // 2, _SMALL_STRIDE)
  rng = np.random.default_rng(5)
  probs, context = _inputs(rng, 2, 8, 8, cfg.num_depth_bins, 3)  # twice the rows
  got = np.asarray(_lift_splat_jit(cfg, _SMALL_HW, stride, 1)(probs, context, K, cam_to_ego))
  want, closest = ref.lift_splat(probs, context, K, cam_to_ego, _SMALL_HW, stride, cfg, 1)
  assert closest > 1e-4
  assert np.count_nonzero(np.abs(want).sum(-1)) > 20
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  prior = jax.jit(functools.partial(lss.ground_depth_prior, image_hw=_SMALL_HW, stride=stride,
                                    lss_cfg=_GROUND))(K, cam_to_ego)
  assert prior.shape == (2, 8, 8, _GROUND.num_depth_bins)
  for b in range(2):
    np.testing.assert_allclose(np.asarray(prior[b]), ref.ground_depth_prior(
        K[b], cam_to_ego[b], _SMALL_HW, stride, _GROUND), rtol=1e-4, atol=1e-4)


def test_lift_splat_realistic_matmul_equals_segment_sum_equals_twin():
  """The cpu-resnet preset's geometry (96 x 320, stride 8 -> 12 x 40, D = 40), C = 16, crop 32 x 64 + halo 3."""
  preset = kitti_presets.get_config("cpu-resnet")
  cfg = preset.model.lss
  image_hw, stride = preset.data.image_hw, preset.model.encoder.output_stride
  assert (image_hw, stride, cfg.num_depth_bins, cfg.crop_shape) == ((96, 320), 8, 40, (32, 64))
  K = geometry.resize_intrinsics(K_KITTI, KITTI_HW, image_hw)
  K2 = K.copy()
  K2[0, 2] += 3.3  # a second camera with another principal point
  K = np.stack([K, K2]).astype(np.float32)
  cam_to_ego = np.stack([geometry.CAM_TO_EGO] * 2)
  rng = np.random.default_rng(3)
  probs, context = _inputs(rng, 2, 12, 40, cfg.num_depth_bins, 16)
  outs = {}
  for splat in ("matmul", "segment_sum"):
    fn = _lift_splat_jit(dataclasses.replace(cfg, splat=splat), image_hw, stride, 3)
    outs[splat] = np.asarray(fn(probs, context, K, cam_to_ego))
  assert outs["matmul"].shape == (2, 38, 70, 16)
  np.testing.assert_allclose(outs["matmul"], outs["segment_sum"], rtol=1e-5, atol=1e-5)
  want, closest = ref.lift_splat(probs, context, K, cam_to_ego, image_hw, stride, cfg, 3)
  assert closest > 1e-4
  np.testing.assert_allclose(outs["matmul"], want, rtol=1e-5, atol=1e-4)
  occupied = np.abs(want).sum(-1) > 0
  assert 0.2 < occupied[0].mean() < 0.9  # a camera wedge, not everything, not nothing


@pytest.mark.parametrize("splat", ["matmul", "segment_sum"])
def test_lift_splat_gradients(splat):
  cfg = dataclasses.replace(_SMALL, splat=splat, depth_step_m=2.0)  # D = 4
  K, cam_to_ego = _small_cameras()
  rng = np.random.default_rng(4)
  probs, context = _inputs(rng, 2, 4, 8, 4, 2)
  fn = _lift_splat_jit(cfg, _SMALL_HW, _SMALL_STRIDE, 1)
  check_grads(lambda p, c: fn(p, c, K, cam_to_ego), (probs, context), order=1, modes=("rev",),
              atol=1e-2, rtol=1e-2)
  # K and cam_to_ego get no gradient (geometry is stop_gradient'ed).
  grads = jax.grad(lambda k, t: jnp.sum(fn(probs, context, k, t) ** 2), argnums=(0, 1))(
      K, cam_to_ego)
  assert not np.asarray(grads[0]).any() and not np.asarray(grads[1]).any()


def test_lift_splat_one_point_lands_in_hand_computed_cell():
  """KITTI geometry (1241 x 376, stride 16, paper grid): one pixel, one depth bin, one cell.

  Feature cell (i, j) = (14, 30) looks through pixel (u, v) = (16 * 30 + 7.5, 16 * 14 + 7.5) =
  (487.5, 231.5). At depth bin 16 (d = 10 m):
    x_cam = 10 (487.5 - 607.19) / 718.856 = -1.66498, y_cam = 10 (231.5 - 185.22) / 718.856 = 0.64380
    ego (x, y, z) = (10, 1.66498, -0.64380) -> cell (floor(61.2 / 0.8), floor(52.86498 / 0.8))
    = (76, 66), i.e. (12, 34) in the crop that starts at cell (64, 32).
  """
  cfg = config_lib.LSSConfig()
  h, w = geometry.feature_hw(KITTI_HW, 16)
  assert (h, w) == (24, 78)
  probs = np.zeros((1, h, w, 112), np.float32)
  probs[0, 14, 30, 16] = 0.25
  context = np.zeros((1, h, w, 2), np.float32)
  context[0, 14, 30] = [2.0, -4.0]
  out = np.array(_lift_splat_jit(cfg, KITTI_HW, 16, 0)(
      probs, context, K_KITTI[None].astype(np.float32), geometry.CAM_TO_EGO[None]))
  assert out.shape == (1, 32, 64, 2)
  np.testing.assert_allclose(out[0, 12, 34], [0.5, -1.0], rtol=1e-6)
  out[0, 12, 34] = 0
  assert not out.any()


def test_bev_cell_ids_route_outside_points_to_last_segment():
  K, cam_to_ego = _small_cameras()
  ids = np.asarray(jax.jit(functools.partial(lss.bev_cell_ids, image_hw=_SMALL_HW,
                                             stride=_SMALL_STRIDE, lss_cfg=_SMALL, halo=1))(
                                                 K, cam_to_ego))
  assert ids.shape == (2, 8, 4, 8) and ids.dtype == np.int32
  assert ids.min() >= 0 and ids.max() == 10 * 10  # the discarded segment is used, nothing beyond
  assert (ids < 100).any()


def test_lift_splat_bad_inputs():
  K, cam_to_ego = _small_cameras()
  probs, context = _inputs(np.random.default_rng(5), 2, 4, 8, _SMALL.num_depth_bins, 3)
  call = functools.partial(lss.lift_splat, image_hw=_SMALL_HW, stride=_SMALL_STRIDE)
  with pytest.raises(ValueError, match=r"depth_probs f32\[B, 4, 8, 8\]"):
    call(probs[..., :5], context, K, cam_to_ego, lss_cfg=_SMALL)
  with pytest.raises(ValueError, match="context"):
    call(probs, context[:, :3], K, cam_to_ego, lss_cfg=_SMALL)
  with pytest.raises(ValueError, match="LSSConfig.splat"):
    call(probs, context, K, cam_to_ego, lss_cfg=dataclasses.replace(_SMALL, splat="dense"))
  with pytest.raises(ValueError, match="must lie inside grid_shape"):
    call(probs, context, K, cam_to_ego, lss_cfg=dataclasses.replace(_SMALL, crop_x0=10))
  with pytest.raises(ValueError, match=r"K f32\[B, 3, 3\]"):
    call(probs, context, K[0], cam_to_ego, lss_cfg=_SMALL)


_GROUND = dataclasses.replace(_SMALL, depth_prior="ground", depth_prior_sigma_m=0.7,
                              ground_z_m=-1.2)


def test_ground_depth_prior_matches_twin():
  K, cam_to_ego = _small_cameras()  # second camera: rotated, 0.1 m up, wider field of view
  got = jax.jit(functools.partial(lss.ground_depth_prior, image_hw=_SMALL_HW, stride=_SMALL_STRIDE,
                                  lss_cfg=_GROUND))(K, cam_to_ego)
  assert got.shape == (2, 4, 8, _GROUND.num_depth_bins)
  for b in range(2):
    want = ref.ground_depth_prior(K[b], cam_to_ego[b], _SMALL_HW, _SMALL_STRIDE, _GROUND)
    assert np.count_nonzero(want.any(-1)) >= 8  # some cells see the ground in range
    assert not want[0].any()  # the top row looks above the horizon: flat
    np.testing.assert_allclose(np.asarray(got[b]), want, rtol=1e-4, atol=1e-4)


def test_ground_depth_prior_kitti_hand_value():
  # Level KITTI camera 1.65 m above the road: row centre v meets it at z = 1.65 fy / (v - cy).
  cfg = dataclasses.replace(kitti_presets.get_config("paper").model.lss, depth_prior="ground")
  stride = 16
  prior = np.asarray(lss.ground_depth_prior(K_KITTI[None].astype(np.float32),
                                            geometry.CAM_TO_EGO[None], image_hw=KITTI_HW,
                                            stride=stride, lss_cfg=cfg))[0]
  bins = np.asarray(lss.depth_bins(cfg))
  for i in range(prior.shape[0]):
    v = stride * i + (stride - 1) / 2.0
    ground = 1.65 * K_KITTI[1, 1] / (v - K_KITTI[1, 2]) if v > K_KITTI[1, 2] else np.inf
    if cfg.depth_min_m <= ground <= cfg.depth_max_m:
      assert bins[np.argmax(prior[i, 0])] == pytest.approx(ground, abs=cfg.depth_step_m / 2 + 1e-4)
      np.testing.assert_allclose(prior[i, 5], -0.5 * (bins - ground) ** 2, rtol=1e-3, atol=1e-3)
    else:
      assert not prior[i].any(), f"row {i} (ground at {ground} m) must be flat"


def test_depth_prior_none_and_bad_values():
  K, cam_to_ego = _small_cameras()
  kw = dict(image_hw=_SMALL_HW, stride=_SMALL_STRIDE)
  assert lss.ground_depth_prior(K, cam_to_ego, lss_cfg=_SMALL, **kw) is None
  with pytest.raises(ValueError, match="depth_prior: expected one of"):
    lss.ground_depth_prior(K, cam_to_ego, lss_cfg=dataclasses.replace(_SMALL, depth_prior="road"),
                           **kw)
  with pytest.raises(ValueError, match="depth_prior_sigma_m"):
    lss.ground_depth_prior(K, cam_to_ego, lss_cfg=dataclasses.replace(_GROUND,
                                                                      depth_prior_sigma_m=0.0), **kw)
