"""The benchmark's kernel variants against the NumPy twins (bevodom_jax/reference/), under jax.jit.

Lift-splat: "scatter_add", "cumsum" (LSS QuickCumsum, with its custom backward) and "columns"
(rows summed per column on a level camera, else "matmul") beside "matmul" / "segment_sum".
Correlation: "banded" (block Gram matmuls) beside "slice" / "roll", at small edge-case shapes and
at the model's real shapes in the model's composed form.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from bevodom_jax import config as config_lib
from bevodom_jax import correlation, geometry, lss
from bevodom_jax.reference import correlation as ref_corr
from bevodom_jax.reference import lss as ref_lss
from experiments.configs import kitti as kitti_presets

from _lss_testlib import (K_KITTI, KITTI_HW, SMALL as _SMALL, SMALL_HW as _SMALL_HW,
                          SMALL_STRIDE as _SMALL_STRIDE, small_cameras as _small_cameras)
NEW_SPLATS = ("scatter_add", "cumsum", "columns")

def _inputs(seed, batch, h, w, depths, channels):
  rng = np.random.default_rng(seed)
  logits = rng.standard_normal((batch, h, w, depths))
  probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
  return probs.astype(np.float32), rng.standard_normal((batch, h, w, channels)).astype(np.float32)


def _lift_splat(lss_cfg, image_hw, stride, halo):
  return jax.jit(functools.partial(lss.lift_splat, image_hw=image_hw, stride=stride,
                                   lss_cfg=lss_cfg, halo=halo))


# ---------------------------------------------------------------------------------------------
# Lift-splat.


def test_every_splat_has_a_parity_test_and_the_default_splat_matches_twin():
  """Every lss.SPLATS name is parametrised in a twin-parity test ("matmul" / "segment_sum" in
  tests/test_lss.py, NEW_SPLATS here), and lift_splat with the default LSSConfig.splat (the one
  the model runs; _SMALL leaves it unset) gives the twin's values under jit."""
  assert set(lss.SPLATS) == {"matmul", "segment_sum", *NEW_SPLATS}
  assert _SMALL.splat == config_lib.LSSConfig().splat in lss.SPLATS
  K, cam_to_ego = _small_cameras()
  probs, context = _inputs(3, 2, 4, 8, _SMALL.num_depth_bins, 3)
  got = np.asarray(_lift_splat(_SMALL, _SMALL_HW, _SMALL_STRIDE, 1)(probs, context, K, cam_to_ego))
  want, closest = ref_lss.lift_splat(probs, context, K, cam_to_ego, _SMALL_HW, _SMALL_STRIDE,
                                     _SMALL, 1)
  assert closest > 1e-4
  assert np.count_nonzero(np.abs(want).sum(-1)) > 20
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _pitched(cam_to_ego, radians):
  """cam_to_ego followed by a pitch about ego y: ego x, y of a ray point then depend on the row."""
  c, s = np.cos(radians), np.sin(radians)
  pitch = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]])
  return (pitch @ np.asarray(cam_to_ego, np.float64)).astype(np.float32)


def test_row_invariance_detects_level_and_pitched_cameras():
  K, cam_to_ego = _small_cameras()  # level (one with yaw and a height offset): invariant
  fn = jax.jit(functools.partial(lss.bev_cell_ids, image_hw=_SMALL_HW, stride=_SMALL_STRIDE,
                                 lss_cfg=_SMALL, halo=1))
  num_cells = 10 * 10
  ids = fn(K, cam_to_ego)
  invariant, column_ids = lss.row_invariant_cells(ids, num_cells)
  assert bool(invariant)
  kept = np.asarray(ids) != num_cells
  assert kept.any() and not kept.all()
  # Every kept point sits in its column's cell.
  np.testing.assert_array_equal(np.where(kept, np.asarray(column_ids)[:, :, None, :], num_cells),
                                np.asarray(ids))
  pitched = np.stack([_pitched(t, 0.1) for t in cam_to_ego])
  assert not bool(lss.row_invariant_cells(fn(K, pitched), num_cells)[0])


@pytest.mark.parametrize("halo", [0, 2])
@pytest.mark.parametrize("splat", NEW_SPLATS)
def test_new_splats_small_match_twin(splat, halo):
  cfg = dataclasses.replace(_SMALL, splat=splat)
  K, cam_to_ego = _small_cameras()
  probs, context = _inputs(2, 2, 4, 8, cfg.num_depth_bins, 3)
  got = np.asarray(_lift_splat(cfg, _SMALL_HW, _SMALL_STRIDE, halo)(probs, context, K, cam_to_ego))
  want, closest = ref_lss.lift_splat(probs, context, K, cam_to_ego, _SMALL_HW, _SMALL_STRIDE, cfg,
                                     halo)
  assert closest > 1e-4
  assert np.count_nonzero(np.abs(want).sum(-1)) > 20
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  if halo:
    assert not got[:, -halo:].any()  # window rows beyond the full grid stay 0


@pytest.mark.parametrize("splat", NEW_SPLATS)
def test_new_splats_all_points_outside(splat):
  cfg = dataclasses.replace(_SMALL, splat=splat, z_range_m=(50.0, 60.0))  # nothing kept
  K, cam_to_ego = _small_cameras()
  probs, context = _inputs(3, 2, 4, 8, cfg.num_depth_bins, 3)
  got = np.asarray(_lift_splat(cfg, _SMALL_HW, _SMALL_STRIDE, 1)(probs, context, K, cam_to_ego))
  assert got.shape == (2, 10, 10, 3) and not got.any()


def test_all_splats_realistic_shape_match_twin_and_each_other():
  """The cpu-resnet preset's geometry (96 x 320, stride 8 -> 12 x 40, D = 40), C = 16, crop + halo 3."""
  preset = kitti_presets.get_config("cpu-resnet")
  cfg = preset.model.lss
  image_hw, stride = preset.data.image_hw, preset.model.encoder.output_stride
  K = geometry.resize_intrinsics(K_KITTI, KITTI_HW, image_hw)
  K2 = K.copy()
  K2[0, 2] += 3.3
  K = np.stack([K, K2]).astype(np.float32)
  cam_to_ego = np.stack([geometry.CAM_TO_EGO] * 2).astype(np.float32)
  probs, context = _inputs(4, 2, 12, 40, cfg.num_depth_bins, 16)
  want, closest = ref_lss.lift_splat(probs, context, K, cam_to_ego, image_hw, stride, cfg, 3)
  assert closest > 1e-4
  for splat in lss.SPLATS:
    fn = _lift_splat(dataclasses.replace(cfg, splat=splat), image_hw, stride, 3)
    got = np.asarray(fn(probs, context, K, cam_to_ego))
    assert got.shape == (2, 38, 70, 16)
    # cumsum: float32 prefix sums over 2 x 15360 points, differences lose ~1e-6 of the prefix.
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4, err_msg=splat)


@pytest.mark.parametrize("halo", [0, 2])
def test_columns_splat_on_a_pitched_camera_matches_twin(halo):
  """Cells depend on the row: "columns" must take its "matmul" branch and stay exact."""
  cfg = dataclasses.replace(_SMALL, splat="columns")
  K, cam_to_ego = _small_cameras()
  cam_to_ego = np.stack([_pitched(cam_to_ego[0], 0.13), _pitched(cam_to_ego[1], -0.08)])
  probs, context = _inputs(9, 2, 4, 8, cfg.num_depth_bins, 3)
  got = np.asarray(_lift_splat(cfg, _SMALL_HW, _SMALL_STRIDE, halo)(probs, context, K, cam_to_ego))
  want, closest = ref_lss.lift_splat(probs, context, K, cam_to_ego, _SMALL_HW, _SMALL_STRIDE, cfg,
                                     halo)
  assert closest > 1e-4
  assert np.count_nonzero(np.abs(want).sum(-1)) > 20
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


# Pitch 0.12: "columns" takes its checkpointed "matmul" branch.
@pytest.mark.parametrize("splat,pitch", [(s, 0.0) for s in NEW_SPLATS] + [("columns", 0.12)])
def test_new_splats_gradients(splat, pitch):
  cfg = dataclasses.replace(_SMALL, splat=splat, depth_step_m=2.0)  # D = 4
  K, cam_to_ego = _small_cameras()
  cam_to_ego = np.stack([_pitched(t, pitch) for t in cam_to_ego])
  probs, context = _inputs(5, 2, 4, 8, 4, 2)
  fn = _lift_splat(cfg, _SMALL_HW, _SMALL_STRIDE, 1)
  check_grads(lambda p, c: fn(p, c, K, cam_to_ego), (probs, context), order=1, modes=("rev",),
              atol=1e-2, rtol=1e-2)


def test_cumsum_custom_backward_equals_segment_sum_gradient():
  """QuickCumsum's backward (each point gets its cell's gradient) at a realistic shape."""
  preset = kitti_presets.get_config("cpu-resnet")
  image_hw, stride = preset.data.image_hw, preset.model.encoder.output_stride
  K = np.stack([geometry.resize_intrinsics(K_KITTI, KITTI_HW, image_hw)] * 2).astype(np.float32)
  cam_to_ego = np.stack([geometry.CAM_TO_EGO] * 2).astype(np.float32)
  probs, context = _inputs(6, 2, 12, 40, preset.model.lss.num_depth_bins, 8)
  g = np.random.default_rng(7).standard_normal((2, 38, 70, 8)).astype(np.float32)
  grads = {}
  for splat in ("segment_sum", "cumsum"):
    fn = functools.partial(lss.lift_splat, image_hw=image_hw, stride=stride, halo=3,
                           lss_cfg=dataclasses.replace(preset.model.lss, splat=splat))
    loss = lambda p, c: jnp.sum(fn(p, c, K, cam_to_ego) * g)
    grads[splat] = jax.jit(jax.grad(loss, argnums=(0, 1)))(probs, context)
  for a, b in zip(grads["cumsum"], grads["segment_sum"]):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(b)).max() > 0.1


def test_quick_cumsum_runs_and_back_index():
  """Hand example: sorted ranks [0, 0, 2, 2, 2, 5] -> kept [F, T, F, F, T, T], run sums."""
  x = jnp.arange(1.0, 7.0)[:, None]  # [6, 1]
  ranks = jnp.array([0, 0, 2, 2, 2, 5])
  sums, kept = jax.jit(lss._quick_cumsum)(x, ranks)
  np.testing.assert_array_equal(np.asarray(kept), [False, True, False, False, True, True])
  np.testing.assert_allclose(np.asarray(sums)[np.asarray(kept), 0], [3.0, 12.0, 6.0])
  # Backward: every point gets the gradient of its run's kept row.
  g = jnp.array([[10.0], [20.0], [30.0], [40.0], [50.0], [60.0]])
  _, vjp = jax.vjp(lambda v: lss._quick_cumsum(v, ranks)[0], x)
  np.testing.assert_allclose(np.asarray(vjp(g)[0])[:, 0], [20, 20, 50, 50, 50, 60])


# ---------------------------------------------------------------------------------------------
# Correlation.


def _maps(seed, shape):
  rng = np.random.default_rng(seed)
  return (rng.standard_normal(shape).astype(np.float32),
          rng.standard_normal(shape).astype(np.float32))


def test_every_backends_default_impl_is_a_form_and_matches_twin():
  """With no impl, local_/halo_correlation use default_impl(): on every backend (a measured one or
  not) that is a form in IMPLS, each of those forms and the call without impl give the twin's
  values under jit, and every form is parametrised in a parity test (test_correlation.py: "slice",
  "roll"; here: "banded")."""
  assert set(correlation.IMPLS) == {"slice", "roll", "banded"}
  defaults = {correlation.default_impl(b) for b in (*correlation.FASTEST_IMPL, "no-such-backend")}
  assert defaults <= set(correlation.IMPLS) and correlation.default_impl() in defaults
  r = 2
  f1, f2 = _maps(11, (2, 9, 13, 4))
  h1, h2 = _maps(12, (2, 9 + 2 * r, 13 + 2 * r, 4))
  want_local = ref_corr.local_correlation_loops(f1, f2, r)
  want_halo = ref_corr.halo_correlation(h1, h2, r)
  for impl in (*sorted(defaults), None):
    local = jax.jit(functools.partial(correlation.local_correlation, max_shift=r, impl=impl))
    halo = jax.jit(functools.partial(correlation.halo_correlation, max_shift=r, impl=impl))
    np.testing.assert_allclose(np.asarray(local(f1, f2)), want_local, rtol=1e-5, atol=1e-5,
                               err_msg=str(impl))
    np.testing.assert_allclose(np.asarray(halo(h1, h2)), want_halo, rtol=1e-5, atol=1e-5,
                               err_msg=str(impl))


# Y not a multiple of the block, Y < block, r = 0, r >= X and Y (those channels are 0).
@pytest.mark.parametrize("shape,max_shift,block", [((1, 5, 6, 3), 0, 16), ((2, 5, 6, 3), 1, 4),
                                                   ((2, 9, 37, 4), 3, 16), ((1, 3, 2, 2), 4, 3),
                                                   ((2, 7, 11, 5), 2, 1)])
def test_banded_local_matches_loop_twin(shape, max_shift, block):
  f1, f2 = _maps(1, shape)
  r = max_shift
  fn = jax.jit(lambda a, b: correlation._correlation_banded(
      a, jnp.pad(b, ((0, 0), (r, r), (r, r), (0, 0))), r, block=block))
  np.testing.assert_allclose(np.asarray(fn(f1, f2)), ref_corr.local_correlation_loops(f1, f2, r),
                             rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape,max_shift", [((2, 12, 9, 4), 2), ((1, 5, 3, 2), 1),
                                             ((2, 38, 70, 6), 3)])
def test_banded_halo_matches_twin(shape, max_shift):
  f1, f2 = _maps(2, shape)
  fn = jax.jit(functools.partial(correlation.halo_correlation, max_shift=max_shift,
                                 impl="banded"))
  np.testing.assert_allclose(np.asarray(fn(f1, f2)), ref_corr.halo_correlation(f1, f2, max_shift),
                             rtol=1e-5, atol=1e-5)


def test_banded_gradients():
  f1, f2 = _maps(3, (2, 5, 4, 3))
  fn = jax.jit(functools.partial(correlation.local_correlation, max_shift=2, impl="banded"))
  check_grads(fn, (f1, f2), order=1, modes=("rev",), atol=1e-2, rtol=1e-2)
  h1, h2 = _maps(4, (1, 7, 6, 2))
  fn = jax.jit(functools.partial(correlation.halo_correlation, max_shift=1, impl="banded"))
  check_grads(fn, (h1, h2), order=1, modes=("rev",), atol=1e-2, rtol=1e-2)


def _composed(fn_name, r, impl):
  """The model's use: correlation / C, then a channels-first round trip, under jit."""

  def composed(f1, f2):
    corr = getattr(correlation, fn_name)(f1, f2, r, impl=impl) / f1.shape[-1]  # [B, X, Y, K]
    return jnp.moveaxis(jnp.moveaxis(corr, -1, 1), 1, -1)

  return jax.jit(composed)


def test_roll_regression_2x128x128x8_divide_moveaxis():
  """jax 0.10.2 CPU: a jitted vmap of dynamic rolls + `/ C` + moveaxis at 2x128x128x8 returned
  wrong values while eager was right (DESIGN.md "Known backend bugs")."""
  f1, f2 = _maps(5, (2, 128, 128, 8))
  want = ref_corr.local_correlation(f1, f2, 3) / 8
  got = np.asarray(_composed("local_correlation", 3, "roll")(f1, f2))
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  eager = np.asarray(correlation.local_correlation(f1, f2, 3, impl="roll")) / 8
  np.testing.assert_allclose(eager, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("impl", correlation.IMPLS)
def test_every_form_real_shapes_composed_and_backward(impl):
  """Full grid 2x128x128x8 (zero padding) and crop + halo 2x38x70x80 at r = 3, forward in the
  composed form and the backward pass (bilinearity: <d/df1 <g, corr>, h> = <g, corr(h, f2)>)."""
  for fn_name, shape, seed in (("local_correlation", (2, 128, 128, 8), 6),
                               ("halo_correlation", (2, 38, 70, 80), 7)):
    twin = getattr(ref_corr, fn_name)
    f1, f2 = _maps(seed, shape)
    want = twin(f1, f2, 3) / shape[-1]
    np.testing.assert_allclose(np.asarray(_composed(fn_name, 3, impl)(f1, f2)), want, rtol=1e-5,
                               atol=1e-5, err_msg=f"{impl} {fn_name}")
    h1, _ = _maps(seed + 10, shape)
    g = np.random.default_rng(seed + 20).standard_normal(want.shape).astype(np.float32)
    fn = getattr(correlation, fn_name)
    d1 = jax.jit(jax.grad(lambda a, b: jnp.sum(fn(a, b, 3, impl=impl) * g)))(f1, f2)
    np.testing.assert_allclose(np.sum(np.asarray(d1, np.float64) * h1),
                               np.sum(g * twin(h1, f2, 3)), rtol=1e-4)


def test_lift_splat_then_every_correlation_form():
  """Composition as in the model: lift-splat (crop + halo) -> halo correlation / C, per form."""
  preset = kitti_presets.get_config("cpu-resnet")
  cfg = dataclasses.replace(preset.model.lss, context_channels=8)
  image_hw, stride = preset.data.image_hw, preset.model.encoder.output_stride
  K = np.stack([geometry.resize_intrinsics(K_KITTI, KITTI_HW, image_hw)] * 4).astype(np.float32)
  K[1::2, 0, 2] += 2.0  # frame t+1 sees the scene from another principal point
  cam_to_ego = np.stack([geometry.CAM_TO_EGO] * 4).astype(np.float32)
  probs, context = _inputs(8, 4, 12, 40, cfg.num_depth_bins, 8)
  bev_want, _ = ref_lss.lift_splat(probs, context, K, cam_to_ego, image_hw, stride, cfg, 3)
  want = ref_corr.halo_correlation(bev_want[0::2], bev_want[1::2], 3) / 8
  for impl in correlation.IMPLS:

    def model_like(p, c, impl=impl):
      bev = lss.lift_splat(p, c, K, cam_to_ego, image_hw=image_hw, stride=stride, lss_cfg=cfg,
                           halo=3).reshape(2, 2, 38, 70, 8)  # [B, T, X', Y', C]
      return correlation.halo_correlation(bev[:, 0], bev[:, 1], 3, impl=impl) / 8

    got = np.asarray(jax.jit(model_like)(probs, context))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4, err_msg=impl)
    assert np.abs(want).max() > 1e-3
