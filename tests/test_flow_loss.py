"""Dense correlation supervision: GT flow and losses (the correlation's cross-entropy and the flow
head's EPE) vs their loop twins (under jit), physics, and the flow head in the train step."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import _train_testlib as lib
from bevodom_jax import config as config_lib
from bevodom_jax import correlation
from bevodom_jax import lss as lss_lib
from bevodom_jax import poses
from bevodom_jax.reference import losses as ref_losses
from bevodom_jax.train import losses
from bevodom_jax.train import sharding
from bevodom_jax.train import step as train_lib

fast_compiles = pytest.fixture(scope="module")(lib.fast_compiles_fixture)

LSS = dataclasses.replace(config_lib.LSSConfig(), crop_x0=64, crop_y0=32, crop_shape=(12, 20))


def test_flow_targets_match_reference_under_jit():
  rel = np.array([[1.3, 0.2, 0.05], [0.0, 0.0, 0.0], [2.1, -0.4, -0.3]], np.float32)
  got = jax.jit(functools.partial(losses.flow_targets, lss_cfg=LSS))(rel)
  want = ref_losses.flow_targets(rel, LSS.grid_min_m, LSS.cell_m, LSS.crop_x0, LSS.crop_y0,
                                 LSS.crop_shape)
  np.testing.assert_allclose(np.asarray(got), want, atol=2e-5)


def test_flow_targets_physics():
  """From two ego poses, in the data's convention (rel_3dof = T_{t+1<-t} = inv(E_{t+1}) E_t):
  the world point under cell centre p of frame t, seen from frame t+1."""
  # Driving 1.6 m (2 cells) straight ahead: every static cell comes 2 cells closer.
  forward = poses.se3_to_3dof(np.linalg.inv(poses.se3_from_3dof(1.6, 0.0, 0.0)) @ np.eye(4))
  np.testing.assert_allclose(forward, [-1.6, 0.0, 0.0], atol=1e-12)
  flow = np.asarray(losses.flow_targets(jnp.asarray(forward[None], jnp.float32), LSS))
  np.testing.assert_allclose(flow[..., 0], -2.0, atol=1e-5)
  np.testing.assert_allclose(flow[..., 1], 0.0, atol=1e-5)
  # Turning left on the spot: a point straight ahead moves to the right (negative y).
  lss = dataclasses.replace(LSS, crop_y0=63, crop_shape=(12, 2))  # y cells -0.8.. and 0..0.8 m
  left = poses.se3_to_3dof(np.linalg.inv(poses.se3_from_3dof(0.0, 0.0, 0.1)) @ np.eye(4))
  flow = np.asarray(losses.flow_targets(jnp.asarray(left[None], jnp.float32), lss))
  assert np.all(flow[0, 4:, :, 1] < 0)
  # Any planar motion: p -> inv(E_{t+1}) E_t p, with 4 x 4 matrices.
  E0, E1 = poses.se3_from_3dof(3.0, -2.0, 0.7), poses.se3_from_3dof(4.1, -1.5, 0.78)
  rel = poses.se3_to_3dof(np.linalg.inv(E1) @ E0)
  flow = np.asarray(losses.flow_targets(jnp.asarray(rel[None], jnp.float32), LSS))[0]
  px, py = (np.asarray(a) for a in lss_lib.crop_cell_centres(LSS))
  for i, j in [(0, 0), (5, 7), (11, 19), (3, 12)]:
    p = np.array([px[i, j], py[i, j], 0.0, 1.0])
    q = np.linalg.inv(E1) @ E0 @ p
    np.testing.assert_allclose(flow[i, j], (q[:2] - p[:2]) / LSS.cell_m, atol=1e-4)


def test_soft_target_is_bilinear_and_sums_to_one():
  flow = jnp.array([[[[-1.25, 0.5]]]])
  w = np.asarray(losses.flow_soft_target(flow, 2)).reshape(5, 5)  # [dx + 2, dy + 2]
  assert w.sum() == pytest.approx(1.0)
  assert w[0, 2] == pytest.approx(0.25 * 0.5) and w[1, 2] == pytest.approx(0.75 * 0.5)
  assert w[1, 3] == pytest.approx(0.75 * 0.5) and w[0, 3] == pytest.approx(0.25 * 0.5)


@pytest.mark.parametrize("epe_weight", [0.0, 0.5])
def test_flow_loss_matches_reference_under_jit(epe_weight):
  rng = np.random.default_rng(0)
  r = 3
  rel = np.array([[1.5, 0.3, 0.04], [2.9, -0.2, 0.2]], np.float32)  # the second leaves the window
  corr = rng.normal(size=(2, *LSS.crop_shape, (2 * r + 1) ** 2)).astype(np.float32)
  valid = (rng.uniform(size=corr.shape) > 0.1).astype(np.float32)
  cfg = config_lib.LossConfig(flow_weight=1.0, flow_temperature=0.3, flow_epe_weight=epe_weight)
  fn = jax.jit(functools.partial(losses.correlation_flow_loss, lss_cfg=LSS, max_shift=r,
                                 loss_cfg=cfg))
  loss, terms = fn(corr, valid, rel)
  flow = ref_losses.flow_targets(rel, LSS.grid_min_m, LSS.cell_m, LSS.crop_x0, LSS.crop_y0,
                                 LSS.crop_shape)
  want, want_terms = ref_losses.correlation_flow_loss(corr, valid, flow, r, 0.3, epe_weight)
  assert 0.0 < want_terms["flow_cells"] < 1.0  # both masks at work
  assert float(loss) == pytest.approx(want, rel=1e-5)
  for key, value in want_terms.items():
    assert float(terms[key]) == pytest.approx(value, rel=1e-5, abs=1e-7), key


def test_flow_loss_prefers_the_true_shift():
  # Two textured maps, the second the first moved 2 cells closer: the correlation of the true
  # pair has a lower flow loss than that of a pair with no motion.
  rng = np.random.default_rng(1)
  r = 3
  world = rng.normal(size=(1, 40, 40, 8)).astype(np.float32)
  lss = dataclasses.replace(LSS, crop_x0=64, crop_y0=44, crop_shape=(16, 40))
  f1 = world[:, 10:26]
  f2 = np.pad(world, ((0, 0), (0, 2), (0, 0), (0, 0)))[:, 12:28]  # content 2 cells closer
  cfg = config_lib.LossConfig(flow_weight=1.0, flow_temperature=1.0)
  corr_true = correlation.local_correlation(jnp.asarray(f1), jnp.asarray(f2), r) / 8
  corr_none = correlation.local_correlation(jnp.asarray(f1), jnp.asarray(f1), r) / 8
  valid = jnp.ones_like(corr_true)
  moved = jnp.array([[-1.6, 0.0, 0.0]])  # T_{t+1<-t} of driving 1.6 m ahead
  loss_true, _ = losses.correlation_flow_loss(corr_true, valid, moved, lss, r, cfg)
  loss_none, _ = losses.correlation_flow_loss(corr_none, valid, moved, lss, r, cfg)
  assert float(loss_true) < float(loss_none) - 0.5


def test_flow_weight_schedule():
  cfg = config_lib.LossConfig(flow_weight=1.0, flow_weight_end=0.2, flow_anneal_steps=100)
  got = [float(losses.flow_weight_at(jnp.int32(s), cfg)) for s in (0, 50, 100, 500)]
  assert got == pytest.approx([1.0, 0.6, 0.2, 0.2])
  assert float(losses.flow_weight_at(jnp.int32(7), config_lib.LossConfig(flow_weight=0.3))) == (
      pytest.approx(0.3))


def test_train_loss_alias():
  cfg = config_lib.apply_overrides(config_lib.Config(), ["train.loss.flow_weight=0.5"])
  assert cfg.loss.flow_weight == 0.5


def test_flow_head_loss_matches_reference_under_jit():
  rng = np.random.default_rng(2)
  r = 3
  rel = np.array([[1.5, 0.3, 0.04], [2.9, -0.2, 0.2]], np.float32)  # the second leaves the window
  valid = (rng.uniform(size=(2, *LSS.crop_shape, (2 * r + 1) ** 2)) > 0.1).astype(np.float32)
  pred = rng.normal(scale=2.0, size=(2, *LSS.crop_shape, 2)).astype(np.float32)
  fn = jax.jit(functools.partial(losses.flow_head_loss, lss_cfg=LSS, max_shift=r))
  loss, terms = fn(pred, valid, rel)
  flow = ref_losses.flow_targets(rel, LSS.grid_min_m, LSS.cell_m, LSS.crop_x0, LSS.crop_y0,
                                 LSS.crop_shape)
  want, want_terms = ref_losses.flow_head_loss(pred, valid, flow, r)
  assert 0.0 < want_terms["flow_cells"] < 1.0  # both masks at work
  assert float(loss) == pytest.approx(want, rel=1e-5)
  for key, value in want_terms.items():
    assert float(terms[key]) == pytest.approx(value, rel=1e-5), key
  # The GT itself scores ~0, and the GT moved by (0.6, 0.8) cells scores 1 cell.
  exact = losses.flow_targets(jnp.asarray(rel), LSS)
  assert float(fn(exact, valid, rel)[0]) < 1e-4
  assert float(fn(exact + jnp.array([0.6, 0.8]), valid, rel)[0]) == pytest.approx(1.0, rel=1e-4)


def test_train_step_trains_the_flow_head(fast_compiles):
  """model.decoder.flow_head adds aux "flow" [B, X, Y, 2]; loss.flow_head_weight adds its EPE to
  the loss and moves the head; without the head the weight is refused with a clear error."""
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  # 0.8 m depth bins (one cell): with the smoke network's 2 m bins no crop cell has features
  # at every shift of its window, so no cell would be supervised.
  cfg = lib.test_config("model.decoder.flow_head=true", "loss.flow_head_weight=0.1",
                        "train.batch_size=2", "model.lss.depth_step_m=0.8")
  state = train_lib.create_train_state(cfg, mesh, train_lib.init_rngs(0)[0])
  before = lib.host_tree(state).params["flow_head"]
  step = train_lib.make_train_step(cfg, mesh)
  rng = sharding.put_replicated(train_lib.init_rngs(0)[1], mesh)
  host_batch = lib.synthetic_batch(cfg, 0)
  host_batch["rel_3dof"] = np.array([[-0.8, 0.0, 0.01], [-1.2, 0.1, -0.02]], np.float32)
  batch = sharding.host_to_global(host_batch, mesh, cfg.train.batch_size)
  state, metrics = step(state, batch, rng)
  assert bool(metrics["finite"])
  assert float(metrics["flow_head_epe_cells"]) > 0 and float(metrics["flow_cells"]) > 0
  pose_only = float(metrics["trans_l1"]) + cfg.loss.rotation_weight * float(metrics["rot_l1"])
  assert float(metrics["loss"]) == pytest.approx(
      pose_only + 0.1 * float(metrics["flow_head_epe_cells"]), rel=1e-4)
  after = lib.host_tree(state).params["flow_head"]
  moved = jax.tree.map(lambda a, b: float(np.max(np.abs(a - b))), before, after)
  assert min(jax.tree.leaves(moved)) > 0
  bad = lib.test_config("loss.flow_head_weight=0.1", "train.batch_size=2")
  bad_state = train_lib.create_train_state(bad, mesh, train_lib.init_rngs(0)[0])
  with pytest.raises(ValueError, match="needs model.decoder.flow_head=true"):
    train_lib.make_train_step(bad, mesh)(bad_state, batch, rng)
