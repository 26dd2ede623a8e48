"""Pose read-out by a rigid fit of the correlation's flow: parity with the loop/SVD twin under
jit, exact recovery of a motion from its own flow, robustness, and gradients into corr."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevodom_jax import config as config_lib
from bevodom_jax import lss
from bevodom_jax.models import bevodom
from bevodom_jax.models import flow_fit
from bevodom_jax.reference import losses as ref_losses
from bevodom_jax.train import losses
from experiments.configs import kitti as presets

LSS = dataclasses.replace(config_lib.LSSConfig(), crop_x0=64, crop_y0=32, crop_shape=(12, 20))
R = 3


def _fit(corr, valid, robust_iters=2, lss_cfg=LSS, local=0):
  fn = jax.jit(functools.partial(flow_fit.flow_fit_pose, lss_cfg=lss_cfg, max_shift=R,
                                 temperature=0.1, robust_iters=robust_iters, local=local))
  out = fn(corr, valid)
  return np.concatenate([np.asarray(out["xy"]), np.asarray(out["cossin"])], -1)


@pytest.mark.parametrize("robust_iters,local", [(0, 0), (2, 0), (2, 1)])
def test_flow_fit_matches_svd_twin_under_jit(robust_iters, local):
  rng = np.random.default_rng(0)
  corr = rng.normal(size=(3, 12, 20, (2 * R + 1) ** 2)).astype(np.float32) * 0.3
  valid = np.ones(corr.shape, np.float32)
  holes = rng.uniform(size=corr.shape[:3]) < 0.3  # cells with some invalid shift: no weight
  valid[holes, 5] = 0.0
  valid[1, :4] = 0.0  # a block of empty cells
  got = _fit(jnp.asarray(corr), jnp.asarray(valid), robust_iters, local=local)
  px, py = (np.asarray(a) for a in lss.crop_cell_centres(LSS))
  want = ref_losses.flow_fit_pose(corr, valid, np.stack([px, py], -1), LSS.cell_m, R, 0.1,
                                  robust_iters, local)
  np.testing.assert_allclose(got, want, atol=2e-4)


def _corr_of_motion(rel):
  """A correlation volume peaked at each cell's GT shift (log of its bilinear target)."""
  target = losses.flow_soft_target(losses.flow_targets(jnp.asarray(rel, jnp.float32), LSS), R)
  return jnp.log(target + 1e-6) * 0.1


@pytest.mark.parametrize("local", [0, 1])
def test_flow_fit_recovers_motion_inside_the_window(local):
  rel = np.array([[1.3, 0.1, 0.02], [0.0, 0.0, 0.0], [-0.7, 0.4, -0.04]])
  got = _fit(_corr_of_motion(rel), None, local=local)
  np.testing.assert_allclose(got[:, :2], rel[:, :2], atol=2e-3)
  np.testing.assert_allclose(np.arctan2(got[:, 3], got[:, 2]), rel[:, 2], atol=2e-4)


def test_local_soft_argmax_is_not_pulled_to_the_centre():
  # A broad distribution peaked at shift (-2, 0) plus a flat floor: the global soft-argmax is
  # pulled toward (0, 0), the local one (3 x 3 around the peak) stays near -2.
  shifts = [(dx, dy) for dx in range(-R, R + 1) for dy in range(-R, R + 1)]
  logits = np.array([-0.5 * ((dx + 2) ** 2 + dy ** 2) for dx, dy in shifts], np.float32)
  corr = jnp.asarray(np.tile(0.1 * np.maximum(logits, -3.0), (1, 12, 20, 1)))
  glob, _ = flow_fit.expected_flow(corr, None, R, 0.1)
  loc, _ = flow_fit.expected_flow(corr, None, R, 0.1, local=1)
  assert float(glob[0, 0, 0, 0]) > -1.8
  assert abs(float(loc[0, 0, 0, 0]) + 2.0) < 0.05


def test_robust_reweighting_ignores_a_patch_of_wrong_flow():
  rel = np.array([[1.2, 0.0, 0.0]])
  corr = np.array(_corr_of_motion(rel))
  wrong = np.asarray(_corr_of_motion(np.array([[-1.6, 1.6, 0.0]])))
  corr[:, :3, :5] = wrong[:, :3, :5]  # 15 of 240 cells see a moving object
  plain = _fit(jnp.asarray(corr), None, robust_iters=0)
  robust = _fit(jnp.asarray(corr), None, robust_iters=3)
  err_plain = np.abs(plain[0, :2] - rel[0, :2]).max()
  err_robust = np.abs(robust[0, :2] - rel[0, :2]).max()
  assert err_plain > 0.1  # the outliers pull the plain fit
  assert err_robust < 0.25 * err_plain


def test_flow_fit_gradient_reaches_the_correlation():
  corr = _corr_of_motion(np.array([[1.0, 0.0, 0.0]]))

  def loss(c):
    out = flow_fit.flow_fit_pose(c, None, LSS, R, temperature=0.1, robust_iters=1)
    return jnp.abs(out["xy"][0, 0] - 1.5)

  grad = np.asarray(jax.grad(loss)(corr))
  assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0


def test_readout_flow_fit_model_has_no_decoder_params():
  cfg = presets.get_config("cpu")
  model_cfg = dataclasses.replace(
      cfg.model, decoder=dataclasses.replace(cfg.model.decoder, readout="flow_fit", refine=False))
  model = bevodom.BEVOdom(model_cfg)
  h, w = cfg.data.image_hw
  images = jax.ShapeDtypeStruct((2, 2, h, w, 3), jnp.float32)
  K = jax.ShapeDtypeStruct((2, 3, 3), jnp.float32)
  rig = jax.ShapeDtypeStruct((2, 4, 4), jnp.float32)
  variables = jax.eval_shape(lambda i, k, c: model.init(jax.random.key(0), i, k, c, train=False),
                             images, K, rig)
  assert "decoder" not in variables["params"]
  pose, _ = jax.eval_shape(lambda v, i, k, c: model.apply(v, i, k, c, train=False), variables,
                           images, K, rig)
  assert pose["xy"].shape == (2, 2) and pose["cossin"].shape == (2, 2)


def test_unknown_readout_is_named():
  cfg = presets.get_config("smoke")
  model_cfg = dataclasses.replace(
      cfg.model, decoder=dataclasses.replace(cfg.model.decoder, readout="svd"))
  with pytest.raises(ValueError, match="model.decoder.readout"):
    bevodom.BEVOdom(model_cfg).init(jax.random.key(0), jnp.zeros((1, 2, 64, 192, 3)),
                                    jnp.tile(jnp.eye(3), (1, 1, 1)),
                                    jnp.tile(jnp.eye(4), (1, 1, 1)), train=False)
