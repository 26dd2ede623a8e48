"""Pose loss and decoder post-processing vs their NumPy twins (under jit)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevodom_jax import config as config_lib
from bevodom_jax.models import pose_decoder
from bevodom_jax.reference import decoder as ref_decoder
from bevodom_jax.reference import losses as ref_losses
from bevodom_jax.train import losses


def _random_pose(rng, batch):
  xy = rng.uniform(-3, 3, (batch, 2)).astype(np.float32)
  yaw_pred = rng.uniform(-np.pi, np.pi, batch)
  cossin = np.stack([np.cos(yaw_pred), np.sin(yaw_pred)], -1).astype(np.float32)
  target = np.concatenate([rng.uniform(-3, 3, (batch, 2)), rng.uniform(-np.pi, np.pi, (batch, 1))],
                          -1).astype(np.float32)
  return xy, cossin, target


@pytest.mark.parametrize("rotation_form", ["relative", "absolute"])
@pytest.mark.parametrize("use_mask", [False, True])
def test_pose_loss_matches_reference(rotation_form, use_mask):
  rng = np.random.default_rng(0)
  batch = 7
  xy, cossin, target = _random_pose(rng, batch)
  # Edge cases: exact prediction, yaw error across the +-pi seam, non-unit (cos, sin).
  xy[0], cossin[0] = target[0, :2], [np.cos(target[0, 2]), np.sin(target[0, 2])]
  target[1, 2], cossin[1] = np.pi - 0.01, [np.cos(-np.pi + 0.02), np.sin(-np.pi + 0.02)]
  cossin[2] *= 0.7
  mask = np.array([True, False, True, True, False, True, True]) if use_mask else None
  cfg = config_lib.LossConfig(rotation_form=rotation_form, rotation_weight=10.0)
  fn = jax.jit(functools.partial(losses.pose_loss, loss_cfg=cfg))
  loss, terms = fn({"xy": xy, "cossin": cossin}, target, mask=mask)
  ref_loss, ref_terms = ref_losses.pose_loss(xy, cossin, target, rotation_form, 10.0, mask)
  np.testing.assert_allclose(float(loss), ref_loss, rtol=1e-5, atol=1e-6)
  assert set(terms) == set(ref_terms)
  for name, value in ref_terms.items():
    np.testing.assert_allclose(float(terms[name]), value, rtol=1e-5, atol=1e-5, err_msg=name)


def test_pose_loss_values_by_hand():
  # One example, t error (0.3, -0.1), yaw error 0.2 rad: relative term = (2 (1 - cos) + 2 sin) / 4.
  cfg = config_lib.LossConfig()
  pose = {"xy": jnp.array([[1.3, -0.1]]), "cossin": jnp.array([[np.cos(0.2), np.sin(0.2)]])}
  loss, terms = losses.pose_loss(pose, jnp.array([[1.0, 0.0, 0.0]]), cfg)
  rot = (2 * (1 - np.cos(0.2)) + 2 * np.sin(0.2)) / 4
  np.testing.assert_allclose(float(terms["trans_l1"]), 0.2, rtol=1e-6)
  np.testing.assert_allclose(float(terms["rot_l1"]), rot, rtol=1e-5)
  np.testing.assert_allclose(float(loss), 0.2 + 10 * rot, rtol=1e-5)
  np.testing.assert_allclose(float(terms["trans_err_m"]), np.hypot(0.3, 0.1), rtol=1e-6)
  np.testing.assert_allclose(float(terms["yaw_err_deg"]), np.degrees(0.2), rtol=1e-5)


def test_pose_loss_mask_excludes_rows_and_all_false_is_zero():
  cfg = config_lib.LossConfig()
  pose = {"xy": jnp.array([[0.0, 0.0], [100.0, 0.0]]), "cossin": jnp.array([[1.0, 0.0]] * 2)}
  target = jnp.zeros((2, 3))
  loss, _ = losses.pose_loss(pose, target, cfg, mask=jnp.array([True, False]))
  assert float(loss) == 0.0
  loss, terms = losses.pose_loss(pose, target, cfg, mask=jnp.array([False, False]))
  assert float(loss) == 0.0 and all(np.isfinite(float(v)) for v in terms.values())


def test_pose_loss_rejects_unknown_rotation_form():
  cfg = dataclasses.replace(config_lib.LossConfig(), rotation_form="quaternion")
  with pytest.raises(ValueError, match="loss.rotation_form"):
    losses.pose_loss({"xy": jnp.zeros((1, 2)), "cossin": jnp.ones((1, 2))}, jnp.zeros((1, 3)), cfg)


def test_pose_to_3dof_matches_reference():
  rng = np.random.default_rng(1)
  xy, cossin, _ = _random_pose(rng, 9)
  cossin[3] = [-1.0, 0.0]  # yaw = pi exactly
  out = jax.jit(losses.pose_to_3dof)({"xy": xy, "cossin": cossin})
  np.testing.assert_allclose(np.asarray(out), ref_losses.pose_to_3dof(xy, cossin), atol=1e-6)


def test_decoder_postprocess_and_pose_matrix_match_reference():
  rng = np.random.default_rng(2)
  xy_raw = rng.normal(0, 2, (6, 2)).astype(np.float32)
  rot_raw = rng.normal(0, 2, (6, 2)).astype(np.float32)
  rot_raw[0] = 0.0  # degenerate: F.normalize leaves the zero vector at zero
  rot_raw[1] = [30.0, -30.0]  # saturated tanh
  pose = jax.jit(pose_decoder.postprocess_heads, static_argnums=2)(xy_raw, rot_raw, 4.0)
  ref_xy, ref_cossin = ref_decoder.postprocess_heads(xy_raw, rot_raw, 4.0)
  np.testing.assert_allclose(np.asarray(pose["xy"]), ref_xy, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(np.asarray(pose["cossin"]), ref_cossin, rtol=1e-6, atol=1e-6)
  assert np.all(np.abs(np.asarray(pose["xy"])) <= 4.0)
  unit = np.linalg.norm(np.asarray(pose["cossin"])[1:], axis=-1)
  np.testing.assert_allclose(unit, 1.0, atol=1e-6)
  matrix = jax.jit(pose_decoder.pose_matrix)(pose)
  np.testing.assert_allclose(np.asarray(matrix), ref_decoder.pose_matrix(ref_xy, ref_cossin),
                             atol=1e-6)


def test_pose_loss_gradients_finite_and_point_downhill():
  cfg = config_lib.LossConfig()
  rng = np.random.default_rng(3)
  xy, cossin, target = _random_pose(rng, 4)

  def loss_of(xy_, cossin_):
    return losses.pose_loss({"xy": xy_, "cossin": cossin_}, target, cfg)[0]

  grads = jax.jit(jax.grad(loss_of, argnums=(0, 1)))(xy, cossin)
  assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
  stepped = loss_of(xy - 1e-3 * grads[0], cossin - 1e-3 * grads[1])
  assert float(stepped) < float(loss_of(xy, cossin))
