"""Frame sharing (`data.pair_chain_length`): a batch of chains encodes each frame once and
computes what encoding every pair's two frames computes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevodom_jax import config as config_lib
from bevodom_jax import models
from bevodom_jax.models import bevodom
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib
from experiments.configs import kitti as presets

import _train_testlib as lib

# Equalities of two programs of the same function, not speed: XLA's cheap compiles.
fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)


def _chained_batch(cfg, chains: int, length: int, seed: int = 0) -> dict:
  """Random pairs laid out as chains: pair k's frame t+1 is pair k+1's frame t (same camera
  along a chain, different cameras per chain)."""
  from bevodom_jax.bench import benchmark as bench
  rng = np.random.default_rng(seed)
  height, width = cfg.data.image_hw
  frames = rng.standard_normal((chains, length + 1, height, width, 3)).astype(np.float32)
  images = np.stack([frames[:, :-1], frames[:, 1:]], 2).reshape(chains * length, 2, height,
                                                                 width, 3)
  K, cam_to_ego = bench.cameras(chains, (height, width), seed=seed + 1)
  K, cam_to_ego = np.repeat(K, length, 0), np.repeat(cam_to_ego, length, 0)
  rel = np.stack([rng.uniform(0.0, 2.0, chains * length), rng.uniform(-0.3, 0.3, chains * length),
                  rng.uniform(-0.2, 0.2, chains * length)], -1).astype(np.float32)
  return {"images": images, "K": K, "cam_to_ego": cam_to_ego, "rel_3dof": rel}


def test_chain_frames_index_the_pairs():
  images = np.arange(6 * 2).reshape(6, 2, 1, 1, 1).astype(np.float32) * np.ones((1, 1, 2, 3, 3))
  images[1:3, 0] = images[0:2, 1]  # chains of 3: pairs 0-2 and 3-5
  images[4:6, 0] = images[3:5, 1]
  K = np.arange(6)[:, None, None] * np.ones((6, 3, 3), np.float32)
  frames, K2, _, index = bevodom.chain_frames(jnp.asarray(images), jnp.asarray(K),
                                              jnp.eye(4)[None].repeat(6, 0), 3)
  assert frames.shape == (8, 2, 3, 3)
  np.testing.assert_array_equal(np.asarray(frames)[np.asarray(index)],
                                images.reshape(12, 2, 3, 3))
  np.testing.assert_array_equal(np.asarray(K2)[:, 0, 0], [0, 0, 1, 2, 3, 3, 4, 5])
  one = bevodom.chain_frames(jnp.asarray(images), jnp.asarray(K), jnp.eye(4)[None].repeat(6, 0), 1)
  assert one[0].shape == (12, 2, 3, 3) and one[3] is None


def _small_cpu_config(form: str = "jit", refine: bool = False):
  """The `cpu` preset at a small image size. Without the refinement stage by default: it
  resamples frame t+1's BEV at the floor() of the first pose (held fixed), so a rounding-level
  change of that pose can move a sample to the next cell. Any two programs of the same function
  then differ there: with it, the gradients of the "slice", "roll" and "banded" correlations
  differed by up to 1e-2 (gradient norm ~1300) even without frame sharing; without it by 3e-5."""
  base = presets.get_config("cpu")
  return dataclasses.replace(
      base, data=dataclasses.replace(base.data, image_hw=(48, 160)),
      model=dataclasses.replace(base.model, decoder=dataclasses.replace(
          base.model.decoder, refine=refine)),
      train=dataclasses.replace(base.train, batch_size=8, step_form=form))


@pytest.mark.parametrize("refine", [False, True])
def test_chained_loss_and_gradients_equal_the_unshared_ones(refine):
  """The `cpu` preset's network (GroupNorm) at a small image size, on a chained batch: loss,
  pose and every parameter gradient with chain_length 4 equal those with every frame encoded
  (gradients on the scale of the largest: some are zero up to rounding). With the refinement
  stage, loss and pose only (`_small_cpu_config`)."""
  cfg = _small_cpu_config(refine=refine)
  batch = _chained_batch(cfg, 2, 4)
  model = models.build_model(cfg.model)
  variables = jax.jit(lambda key: model.init(key, batch["images"], batch["K"],
                                             batch["cam_to_ego"], train=False))(jax.random.key(0))
  leaves, tree = jax.tree.flatten(variables["params"])
  keys = jax.random.split(jax.random.key(1), len(leaves))
  params = jax.tree.unflatten(tree, [p + 0.02 * jax.random.normal(k, p.shape)
                                     for p, k in zip(leaves, keys)])  # non-zero heads
  out = {}
  for length in (1, 4):
    def loss(params, length=length):
      (pose, aux), _ = model.apply({**variables, "params": params}, batch["images"], batch["K"],
                                   batch["cam_to_ego"], train=True, mutable=["batch_stats"],
                                   chain_length=length)
      return jnp.sum(jnp.abs(pose["xy"])) + 1e-3 * jnp.sum(aux["corr"] ** 2), pose
    out[length] = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
  ((v1, pose1), g1), ((v4, pose4), g4) = out[1], out[4]
  np.testing.assert_allclose(float(v4), float(v1), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(pose4["xy"]), np.asarray(pose1["xy"]), rtol=1e-5,
                             atol=1e-6)
  if refine:
    return
  scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(g1))
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g1), jax.tree.leaves(g4)):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5 * scale,
                               err_msg=jax.tree_util.keystr(path))


@pytest.mark.slow  # ~1 min: four train-step compiles; the gradient parity above is not slow
@pytest.mark.parametrize("form", ["jit", "shard_map"])
def test_chained_train_step_reports_the_unshared_loss(form):
  """The train step passes `data.pair_chain_length` to the model: the same loss and gradient
  norm as without sharing (under jit and under shard_map; without the refinement stage, see
  `_small_cpu_config`)."""
  cfg = _small_cpu_config(form)
  mesh = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  batch = sharding_lib.host_to_global(_chained_batch(cfg, 2, 4), mesh, 8)
  init_rng, rng = train_lib.init_rngs(0)
  rng = jax.device_put(rng, sharding_lib.replicated(mesh))
  metrics = {}
  for length in (1, 4):
    c = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, pair_chain_length=length))
    state = train_lib.create_train_state(c, mesh, init_rng)
    metrics[length] = jax.device_get(train_lib.make_train_step(c, mesh)(state, batch, rng)[1])
  for key in ("loss", "grad_norm"):
    np.testing.assert_allclose(metrics[4][key], metrics[1][key], rtol=1e-5, err_msg=key)


def test_chain_length_must_divide_the_batch():
  cfg = presets.get_config("smoke")
  model = models.build_model(cfg.model)
  batch = _chained_batch(cfg, 1, 3)
  with pytest.raises(ValueError, match="chain_length"):
    model.init(jax.random.key(0), batch["images"], batch["K"], batch["cam_to_ego"], train=False,
               chain_length=2)
