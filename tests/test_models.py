"""Networks: shapes at the paper scale (traced), DCN vs its NumPy twin, camera SE, BN modes, and a
real forward/backward/training check of the `smoke` model on CPU."""

import dataclasses
import functools

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from bevodom_jax import correlation
from bevodom_jax import models
from bevodom_jax.reference import deform_conv as ref_deform_conv
from bevodom_jax.train import losses
from experiments.configs import kitti as kitti_configs

import _train_testlib as lib

# KITTI-like camera (docs/reference.md §1.2) scaled to the network input; cam_to_ego as in
# DESIGN.md.
CAM_TO_EGO = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float32)


def _camera(batch, image_hw, fx_scale=1.0):
  height, width = image_hw
  s = width / 1216.0
  K = np.array([[707.09 * s * fx_scale, 0, (width - 1) / 2], [0, 707.09 * s * fx_scale,
                 (height - 1) / 2], [0, 0, 1]], np.float32)
  return np.repeat(K[None], batch, 0), np.repeat(CAM_TO_EGO[None], batch, 0)


# XLA CPU spends ~30 s optimising the smoke model's init (per-param RNG); these tests check
# values, not speed, so compile with most optimisations off (restored after this module).
fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)


def _count(tree):
  return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


# ---------------------------------------------------------------------------------------------
# Shapes.


@pytest.mark.parametrize("depth,channels", [("resnet18", (16, 32, 64, 128)),
                                            ("resnet34", (16, 32, 64, 128)),
                                            ("resnet50", (64, 128, 256, 512))])
def test_resnet_stages_have_ceil_sizes(depth, channels):
  net = models.ResNet(depth, base_width=16)
  images = jax.ShapeDtypeStruct((1, 70, 101, 3), jnp.float32)
  out = jax.eval_shape(lambda x: net.init_with_output(jax.random.key(0), x, train=False)[0],
                       images)
  expected = [(1, -(-70 // s), -(-101 // s), c) for s, c in zip((4, 8, 16, 32), channels)]
  assert [o.shape for o in out] == expected
  assert tuple(models.stage_channels(depth, 16)) == channels


@pytest.mark.parametrize("output_stride", [4, 8, 16])
def test_fpn_aligns_odd_sizes_to_output_stride(output_stride):
  image_hw = (70, 101)
  levels = [jnp.ones((1, -(-70 // s), -(-101 // s), 4)) for s in (4, 8, 16, 32)]
  fpn = models.SecondFPN(image_hw, fpn_channels=3, output_stride=output_stride)
  out = jax.eval_shape(lambda l: fpn.init_with_output(jax.random.key(0), l, train=False)[0],
                       levels)
  assert out.shape == (1, -(-70 // output_stride), -(-101 // output_stride), 12)


def test_fpn_rejects_bad_stride_and_level_sizes():
  levels = [jnp.ones((1, 18, 26, 4)), jnp.ones((1, 9, 13, 4)), jnp.ones((1, 5, 7, 4)),
            jnp.ones((1, 3, 4, 4))]
  with pytest.raises(ValueError, match="output_stride"):
    models.SecondFPN((70, 101), 3, 32).init(jax.random.key(0), levels, train=False)
  with pytest.raises(ValueError, match="level C2"):
    models.SecondFPN((80, 101), 3, 16).init(jax.random.key(0), levels, train=False)


def test_paper_forward_shapes_traced():
  """`paper` preset at batch 2, traced only (docs/reference.md §9 shapes in channels-last
  layout)."""
  cfg = kitti_configs.get_config("paper")
  model = models.build_model(cfg.model)
  batch = 2
  height, width = cfg.data.image_hw
  images = jax.ShapeDtypeStruct((batch, 2, height, width, 3), jnp.float32)
  K = jax.ShapeDtypeStruct((batch, 3, 3), jnp.float32)
  cam_to_ego = jax.ShapeDtypeStruct((batch, 4, 4), jnp.float32)
  rngs = {"params": jax.random.key(0), "dropout": jax.random.key(1)}
  variables = jax.eval_shape(functools.partial(model.init, train=False), rngs, images, K,
                             cam_to_ego)
  (pose, aux), state = jax.eval_shape(
      functools.partial(model.apply, train=False, capture_intermediates=True,
                        mutable=["intermediates"]), variables, images, K, cam_to_ego)
  inter = state["intermediates"]
  levels = inter["backbone"]["__call__"][0]
  assert [l.shape for l in levels] == [(4, 96, 304, 256), (4, 48, 152, 512), (4, 24, 76, 1024),
                                       (4, 12, 38, 2048)]
  assert inter["neck"]["__call__"][0].shape == (4, 24, 76, 512)
  assert inter["depth_net"]["reduce_conv"]["__call__"][0].shape == (4, 24, 76, 512)
  assert aux["depth_probs"].shape == (2, 2, 24, 76, 112)
  assert aux["context"].shape == (2, 2, 24, 76, 80)
  r = cfg.model.correlation.max_shift
  assert cfg.model.correlation.halo and r == 3
  assert aux["bev"].shape == (2, 2, 32 + 2 * r, 64 + 2 * r, 80)
  assert aux["corr"].shape == (2, 32, 64, 49)
  decoder = inter["decoder"]
  assert decoder["conv0"]["__call__"][0].shape == (2, 16, 32, 64)
  assert decoder["conv1"]["__call__"][0].shape == (2, 16, 32, 32)
  assert decoder["conv2"]["__call__"][0].shape == (2, 16, 32, 8)
  assert decoder["fc1"]["__call__"][0].shape == (2, 512)
  assert pose["xy"].shape == (2, 2) and pose["cossin"].shape == (2, 2)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves((pose, aux)))
  params = variables["params"]
  assert _count(params["backbone"]) == 23_508_032  # torchvision ResNet-50 without the fc
  assert "offset_conv" in params["depth_net"]["dcn"] and "aspp" in params["depth_net"]
  # Training mode traces too (dropout rng, batch_stats update).
  _, updates = jax.eval_shape(
      functools.partial(model.apply, train=True, mutable=["batch_stats"],
                        rngs={"dropout": jax.random.key(2)}), variables, images, K, cam_to_ego)
  assert jax.tree.structure(updates["batch_stats"]) == jax.tree.structure(
      variables["batch_stats"])


def test_bfloat16_compute_keeps_float32_params_and_outputs():
  cfg = kitti_configs.get_config("smoke")
  model = models.build_model(dataclasses.replace(cfg.model, dtype="bfloat16"))
  images = jax.ShapeDtypeStruct((1, 2, *cfg.data.image_hw, 3), jnp.float32)
  K = jax.ShapeDtypeStruct((1, 3, 3), jnp.float32)
  cam_to_ego = jax.ShapeDtypeStruct((1, 4, 4), jnp.float32)
  variables = jax.eval_shape(functools.partial(model.init, train=False), jax.random.key(0),
                             images, K, cam_to_ego)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(variables))
  (pose, aux), state = jax.eval_shape(
      functools.partial(model.apply, train=False, capture_intermediates=True,
                        mutable=["intermediates"]), variables, images, K, cam_to_ego)
  assert state["intermediates"]["neck"]["__call__"][0].dtype == jnp.bfloat16
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves((pose, aux)))


def test_build_model_rejects_bad_config():
  cfg = kitti_configs.get_config("smoke").model
  with pytest.raises(ValueError, match="model.dtype"):
    models.build_model(dataclasses.replace(cfg, dtype="float16"))
  bad = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, backbone="resnet101"))
  images = jnp.zeros((1, 2, 64, 192, 3))
  K, cam_to_ego = _camera(1, (64, 192))
  with pytest.raises(ValueError, match="model.encoder.backbone"):
    models.build_model(bad).init(jax.random.key(0), images, K, cam_to_ego, train=False)


# ---------------------------------------------------------------------------------------------
# Deformable convolution.


def test_deform_conv_matches_numpy_twin():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(2, 5, 6, 4)).astype(np.float32)
  kernel = rng.normal(size=(3, 3, 2, 6)).astype(np.float32)
  offsets = rng.normal(0, 1.5, size=(2, 5, 6, 18)).astype(np.float32)
  offsets[0, 0, 0] = [-3.0, 7.5] * 9  # every tap outside the map
  offsets[1, 2, 3, :4] = [1.0, -1.0, 0.0, 2.0]  # integer offsets (no interpolation)
  out = jax.jit(functools.partial(models.deform_conv, groups=2))(x, offsets, kernel)
  ref = ref_deform_conv.deform_conv(x, offsets, kernel, groups=2)
  np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(out)[0, 0, 0], 0.0, atol=1e-6)


def test_deformable_conv_zero_offsets_equal_grouped_conv():
  x = jax.random.normal(jax.random.key(0), (2, 7, 9, 8))
  dcn = models.DeformableConv(8, groups=4, deformable=True)
  variables = dcn.init(jax.random.key(1), x)
  offset_params = variables["params"]["offset_conv"]
  assert all(np.all(np.asarray(p) == 0) for p in jax.tree.leaves(offset_params))
  grouped = models.DeformableConv(8, groups=4, deformable=False)
  grouped_vars = {"params": {"kernel": variables["params"]["kernel"]}}
  out_dcn = jax.jit(dcn.apply)(variables, x)
  out_grouped = jax.jit(grouped.apply)(grouped_vars, x)
  np.testing.assert_allclose(np.asarray(out_dcn), np.asarray(out_grouped), rtol=1e-5, atol=1e-5)
  # The grouped conv really is grouped: it matches the NumPy twin at zero offsets.
  ref = ref_deform_conv.deform_conv(x, np.zeros((2, 7, 9, 18)), variables["params"]["kernel"], 4)
  np.testing.assert_allclose(np.asarray(out_grouped), ref, rtol=1e-5, atol=1e-5)
  # Offsets are learnable: the offset conv gets a nonzero gradient at the zero init.
  grads = jax.jit(jax.grad(lambda v: jnp.sum(dcn.apply(v, x) ** 2)))(variables)
  assert float(jnp.abs(grads["params"]["offset_conv"]["kernel"]).sum()) > 0


def test_deformable_conv_offset_moves_sampling():
  """A constant offset dy = +1 on every tap equals the grouped conv of the map shifted up one row
  (zeros entering at the bottom; row 0 differs: there the shifted map's padding hides x[0]);
  dy = +0.5 averages the two."""
  x = jax.random.normal(jax.random.key(3), (1, 6, 5, 4))
  kernel = jax.random.normal(jax.random.key(4), (3, 3, 2, 4))
  shift = np.zeros((1, 6, 5, 18), np.float32)
  shift[..., 0::2] = 1.0
  moved = jax.jit(functools.partial(models.deform_conv, groups=2))(x, shift, kernel)
  x_up = jnp.concatenate([x[:, 1:], jnp.zeros_like(x[:, :1])], axis=1)
  plain = functools.partial(models.deform_conv, groups=2)
  np.testing.assert_allclose(np.asarray(moved)[:, 1:],
                             np.asarray(plain(x_up, 0 * shift, kernel))[:, 1:], rtol=1e-5,
                             atol=1e-5)
  half = plain(x, 0.5 * shift, kernel)
  np.testing.assert_allclose(np.asarray(half), 0.5 * np.asarray(plain(x, 0 * shift, kernel))
                             + 0.5 * np.asarray(moved), rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Camera SE and BatchNorm.


def test_camera_vector_by_hand():
  K = np.array([[[100.0, 0, 47.5], [0, 120.0, 31.5], [0, 0, 1]]], np.float32)
  vec = np.asarray(models.camera_vector(K, CAM_TO_EGO[None], (64, 96)))
  np.testing.assert_allclose(vec[0, :4], [100 / 96, 120 / 64, 47.5 / 96 - 0.5, 31.5 / 64 - 0.5],
                             rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(vec[0, 4:], CAM_TO_EGO[:3, :4].reshape(-1))


@pytest.mark.parametrize("use_camera_se", [True, False])
def test_camera_se_changes_features_with_K(use_camera_se):
  """Same image features, different fx: the outputs differ iff the camera SE is on, also in train
  mode where the authors' BatchNorm1d zeroed the camera input (docs/reference.md §2.2)."""
  net = models.DepthNet((32, 48), depth_bins=5, context_channels=3, mid_channels=8,
                        num_depth_blocks=1, use_aspp=False, dcn="grouped",
                        use_camera_se=use_camera_se)
  feature = jax.random.normal(jax.random.key(0), (1, 4, 6, 12))
  features = jnp.concatenate([feature, feature])
  K_a, cam_to_ego = _camera(1, (32, 48))
  K_b, _ = _camera(1, (32, 48), fx_scale=1.3)
  K_same = np.concatenate([K_a, K_a])
  K_diff = np.concatenate([K_a, K_b])
  cam_to_ego = np.concatenate([cam_to_ego, cam_to_ego])
  variables = jax.jit(functools.partial(net.init, train=False))(jax.random.key(1), features,
                                                                  K_same, cam_to_ego)
  for train in (False, True):
    apply = jax.jit(functools.partial(net.apply, train=train,
                                      mutable=["batch_stats"] if train else False))
    out_same = apply(variables, features, K_same, cam_to_ego)
    out_diff = apply(variables, features, K_diff, cam_to_ego)
    if train:
      out_same, out_diff = out_same[0], out_diff[0]
    for same, diff in zip(out_same, out_diff):
      np.testing.assert_allclose(np.asarray(same[0]), np.asarray(same[1]), rtol=1e-6, atol=1e-6)
      gap = float(jnp.max(jnp.abs(diff[0] - diff[1])))
      if use_camera_se:
        assert gap > 1e-3, (train, gap)
      else:
        assert gap < 1e-6, (train, gap)


def test_batchnorm_train_vs_eval():
  block = models.BasicBlock(8, stride=2)
  x = jax.random.normal(jax.random.key(0), (3, 8, 8, 4))
  variables = jax.jit(functools.partial(block.init, train=False))(jax.random.key(1), x)
  apply_eval = jax.jit(functools.partial(block.apply, train=False))
  apply_train = jax.jit(functools.partial(block.apply, train=True, capture_intermediates=True,
                                          mutable=["batch_stats", "intermediates"]))
  # Eval: running statistics, so each example is independent of the rest of the batch.
  eval_full = apply_eval(variables, x)
  np.testing.assert_allclose(np.asarray(eval_full[:1]), np.asarray(apply_eval(variables, x[:1])),
                             rtol=1e-5, atol=1e-6)
  # Train: batch statistics, so example 0 depends on the others.
  train_full, state = apply_train(variables, x)
  train_one, _ = apply_train(variables, x[:1])
  assert float(jnp.max(jnp.abs(train_full[:1] - train_one))) > 1e-3
  # Running mean update with flax momentum 0.9 (torch 0.1): new = 0.9 * 0 + 0.1 * batch mean.
  conv1 = state["intermediates"]["conv1"]["__call__"][0]
  np.testing.assert_allclose(np.asarray(state["batch_stats"]["bn1"]["mean"]),
                             0.1 * np.asarray(jnp.mean(conv1, axis=(0, 1, 2))), rtol=1e-4,
                             atol=1e-6)
  # With the updated statistics, eval outputs change.
  updated = {"params": variables["params"], "batch_stats": state["batch_stats"]}
  assert float(jnp.max(jnp.abs(apply_eval(updated, x) - eval_full))) > 1e-4


# ---------------------------------------------------------------------------------------------
# The smoke model, actually run.


@pytest.fixture(scope="module")
def smoke():
  cfg = kitti_configs.get_config("smoke")
  model = models.build_model(cfg.model)
  batch = 2
  rng = np.random.default_rng(0)
  images = rng.normal(size=(batch, 2, *cfg.data.image_hw, 3)).astype(np.float32)
  K, cam_to_ego = _camera(batch, cfg.data.image_hw)
  target = np.array([[1.2, 0.1, 0.05], [0.6, -0.2, -0.1]], np.float32)
  variables = jax.jit(functools.partial(model.init, train=False))(jax.random.key(0), images, K,
                                                                    cam_to_ego)
  return cfg, model, variables, (images, K, cam_to_ego, target)


def test_smoke_eval_forward(smoke):
  cfg, model, variables, (images, K, cam_to_ego, _) = smoke
  apply = jax.jit(functools.partial(model.apply, train=False))
  pose, aux = apply(variables, images, K, cam_to_ego)
  h, w = 64 // 8, 192 // 8
  assert aux["depth_probs"].shape == (2, 2, h, w, cfg.model.lss.num_depth_bins)
  np.testing.assert_allclose(np.asarray(aux["depth_probs"].sum(-1)), 1.0, rtol=1e-5)
  r = cfg.model.correlation.max_shift
  assert aux["bev"].shape == (2, 2, 16 + 2 * r, 32 + 2 * r, cfg.model.lss.context_channels)
  assert aux["corr"].shape == (2, 16, 32, (2 * r + 1) ** 2)
  # The frustum reaches the crop: the BEV maps are not empty.
  assert float(jnp.abs(aux["bev"]).sum()) > 0
  assert np.all(np.abs(np.asarray(pose["xy"])) <= cfg.model.decoder.max_dist_m)
  np.testing.assert_allclose(np.linalg.norm(np.asarray(pose["cossin"]), axis=-1), 1.0, rtol=1e-5)
  for leaf in jax.tree.leaves((pose, aux)):
    assert np.all(np.isfinite(np.asarray(leaf)))
  # Wiring: corr = correlation(frame t, frame t+1) / C, and frame t is index 0 of each pair
  # (swapping the frames swaps the BEV maps; eval-mode BN makes images independent).
  channels = aux["bev"].shape[-1]
  expected = correlation.halo_correlation(aux["bev"][:, 0], aux["bev"][:, 1], r) / channels
  np.testing.assert_allclose(np.asarray(aux["corr"]), np.asarray(expected), rtol=1e-5, atol=1e-7)
  _, aux_swapped = apply(variables, images[:, ::-1], K, cam_to_ego)
  np.testing.assert_allclose(np.asarray(aux_swapped["bev"]), np.asarray(aux["bev"][:, ::-1]),
                             rtol=1e-4, atol=1e-6)
  assert float(jnp.abs(aux["bev"][:, 0] - aux["bev"][:, 1]).max()) > 1e-4


def _staged_forward(model, variables, images, K, cam_to_ego):
  """`BEVOdom`'s stage methods, each on its own part of the variables (`stage_variables`)."""
  batch, _, height, width, _ = images.shape
  frames = images.reshape(2 * batch, height, width, 3)
  K2, cam_to_ego2 = jnp.repeat(K, 2, axis=0), jnp.repeat(cam_to_ego, 2, axis=0)

  def run(stage, *args, **kwargs):
    return model.apply(models.stage_variables(variables, stage), *args, method=stage, **kwargs)

  probs, context = run("encode", frames, K2, cam_to_ego2, train=False)
  bev, occupied = run("to_bev", probs, context, K2, cam_to_ego2, image_hw=(height, width),
                      train=False)
  corr, corr_valid = run("correlate", bev, occupied)
  pose = first_pose = run("decode", corr, train=False)
  if model.cfg.decoder.refine:
    pose = run("refine", bev, occupied, first_pose, train=False)
  out = {"bev": bev, "corr": corr, "corr_valid": corr_valid, "first_pose": first_pose}
  if model.cfg.decoder.flow_head:
    out["flow"] = run("flow", corr, train=False)
  return pose, out


@pytest.mark.parametrize("preset", ["smoke", "cpu", "cpu-one-pass", "cpu+flow_head"])
def test_stage_methods_compose_to_the_model(preset, smoke):
  """`__call__` is the composition of encode / to_bev / correlate / decode [/ flow] [/ refine]
  (what the benchmark times), for both encoder families; the stages' variables partition the
  model's."""
  if preset == "smoke":
    _, model, variables, (images, K, cam_to_ego, _) = smoke
  else:  # the compact encoder with a BEV conv + GroupNorm (+ refinement), at a smaller input
    model_cfg = kitti_configs.get_config("cpu").model
    assert model_cfg.decoder.refine
    if preset != "cpu":
      option = {"cpu-one-pass": {"refine": False}, "cpu+flow_head": {"flow_head": True}}[preset]
      model_cfg = dataclasses.replace(model_cfg, decoder=dataclasses.replace(model_cfg.decoder,
                                                                             **option))
    model = models.build_model(model_cfg)
    assert model.cfg.encoder.backbone == "compact" and model.cfg.correlation.bev_conv_channels
    K, cam_to_ego = _camera(2, (64, 192))
    images = np.random.default_rng(0).normal(size=(2, 2, 64, 192, 3)).astype(np.float32)
    variables = jax.jit(functools.partial(model.init, train=False))(jax.random.key(0), images, K,
                                                                      cam_to_ego)
  for collection, tree in variables.items():
    owners = {name: [s for s in models.STAGES
                     if name in models.stage_variables(variables, s).get(collection, {})]
              for name in tree}
    assert all(len(o) == 1 for o in owners.values()), (collection, owners)
  assert models.stage_variables(variables, "correlate") == {}
  pose, aux = jax.jit(functools.partial(model.apply, train=False))(variables, images, K,
                                                                   cam_to_ego)
  staged_pose, staged = jax.jit(functools.partial(_staged_forward, model))(variables, images, K,
                                                                         cam_to_ego)
  np.testing.assert_allclose(np.asarray(staged["bev"]),
                             np.asarray(aux["bev"]).reshape(staged["bev"].shape), rtol=1e-5,
                             atol=1e-6)
  for key in ("corr", "corr_valid", "flow"):
    if key in aux or key in staged:
      np.testing.assert_allclose(np.asarray(staged[key]), np.asarray(aux[key]), rtol=1e-5,
                                 atol=1e-6)
  for key in ("xy", "cossin"):
    for got, want in ((staged_pose, pose), (staged["first_pose"], aux["first_pose"])):
      np.testing.assert_allclose(np.asarray(got[key]), np.asarray(want[key]), rtol=1e-5,
                                 atol=1e-6)
  assert ("refine_decoder" in variables["params"]) == model.cfg.decoder.refine
  assert ("flow_head" in variables["params"]) == ("flow" in aux) == (preset == "cpu+flow_head")


@pytest.mark.slow
def test_smoke_forward_backward_trains(smoke):
  """Finite, nonzero gradients in every part (also through the lift-splat into the depth head) and
  the loss falls over a few Adam steps on one fixed batch."""
  cfg, model, variables, (images, K, cam_to_ego, target) = smoke
  optimizer = optax.adam(1e-4)

  def loss_fn(params, batch_stats):
    (pose, _), updates = model.apply({"params": params, "batch_stats": batch_stats}, images, K,
                                     cam_to_ego, train=True, mutable=["batch_stats"])
    loss, _ = losses.pose_loss(pose, target, cfg.loss)
    return loss, updates["batch_stats"]

  @jax.jit
  def step(params, batch_stats, opt_state):
    (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch_stats)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), batch_stats, opt_state, loss, grads

  params, batch_stats = variables["params"], variables["batch_stats"]
  opt_state = optimizer.init(params)
  history = []
  for i in range(8):
    params, batch_stats, opt_state, loss, grads = step(params, batch_stats, opt_state)
    history.append(float(loss))
    if i == 0:
      flat = flax.traverse_util.flatten_dict(grads, sep="/")
      assert all(np.all(np.isfinite(np.asarray(g))) for g in flat.values())
      for part in ("backbone", "neck", "depth_net/depth_conv", "depth_net/context_conv",
                   "depth_net/depth_se", "decoder"):
        norm = sum(float(jnp.sum(g**2)) for k, g in flat.items() if k.startswith(part))
        assert norm > 0, part
  assert all(np.isfinite(history))
  assert history[-1] < 0.8 * history[0], history
  # Eval mode after training uses the updated running statistics.
  assert not np.allclose(np.asarray(batch_stats["backbone"]["stem_bn"]["mean"]),
                         np.asarray(variables["batch_stats"]["backbone"]["stem_bn"]["mean"]))


def test_cpu_compact_model_shapes_and_groupnorm_is_per_example():
  """The `cpu` preset (compact encoder, GroupNorm, BEV conv, 48 x 64 crop): shapes, no batch
  statistics anywhere, and each pair's output independent of the other pairs in the batch."""
  cfg = kitti_configs.get_config("cpu")
  model = models.build_model(cfg.model)
  height, width = 64, 192  # smaller than the preset's 96 x 320: the same layers, faster
  K, cam_to_ego = _camera(2, (height, width))
  images = np.random.default_rng(0).normal(size=(2, 2, height, width, 3)).astype(np.float32)
  variables = model.init({"params": jax.random.key(0)}, images, K, cam_to_ego, train=False)
  assert "batch_stats" not in variables or not jax.tree.leaves(variables["batch_stats"])
  assert set(variables["params"]) >= {"encoder", "bev_conv", "bev_norm", "decoder"}
  apply = jax.jit(functools.partial(model.apply, train=True))
  pose, aux = apply(variables, images, K, cam_to_ego)
  r = cfg.model.correlation.max_shift
  row_stride, col_stride = cfg.model.encoder.lift_stride
  assert (row_stride, col_stride) == (2, 8)  # four lifted rows per stride-8 feature row
  assert aux["depth_probs"].shape == (2, 2, height // row_stride, width // col_stride,
                                      cfg.model.lss.num_depth_bins)
  assert aux["bev"].shape == (2, 2, 48 + 2 * r, 64 + 2 * r, 32)
  assert aux["corr"].shape == aux["corr_valid"].shape == (2, 48, 64, (2 * r + 1) ** 2)
  valid = np.asarray(aux["corr_valid"])
  assert set(np.unique(valid)) <= {0.0, 1.0} and 0.1 < valid.mean() < 1.0
  other = images.copy()
  other[1] = 0.0  # change pair 1 only
  pose2, _ = apply(variables, other, K, cam_to_ego)
  np.testing.assert_allclose(np.asarray(pose2["xy"][0]), np.asarray(pose["xy"][0]), rtol=1e-5,
                             atol=1e-6)
  assert not np.allclose(np.asarray(pose2["xy"][1]), np.asarray(pose["xy"][1]))


def test_compact_sub_row_head_is_depth_to_space():
  """lift_rows = k: output row k i + s is the head's s-th channel block at feature row i, and the
  context adds the linear embedding of the (8 / k) x 8 pixel patch of that row (loops over rows,
  columns, sub-rows and patch pixels against the captured block3 output and the kernels)."""
  from bevodom_jax.models.compact import CompactEncoder
  k, depth, ctx = 4, 5, 3
  enc = CompactEncoder(8, depth, ctx, "group", lift_rows=k)
  images = np.random.default_rng(1).normal(size=(1, 32, 48, 3)).astype(np.float32)
  variables = enc.init(jax.random.key(0), images, train=False)
  (logits, context), state = enc.apply(variables, images, train=False,
                                       capture_intermediates=True)
  assert logits.shape == (1, 4 * k, 6, depth) and context.shape == (1, 4 * k, 6, ctx)
  x = np.asarray(state["intermediates"]["block3"]["__call__"][0])[0]  # [4, 6, 16]
  head = variables["params"]["head"]
  W, b = np.asarray(head["kernel"])[0, 0], np.asarray(head["bias"])  # [16, k (D + C)]
  Wf = np.asarray(variables["params"]["fine_patch"]["kernel"])  # [(8 / k) 8 3, C]
  bf = np.asarray(variables["params"]["fine_patch"]["bias"])
  out = np.concatenate([np.asarray(logits), np.asarray(context)], -1)[0]
  rows = 8 // k
  for i in range(x.shape[0]):
    for j in range(x.shape[1]):
      for sub in range(k):
        want = x[i, j] @ W[:, sub * (depth + ctx):(sub + 1) * (depth + ctx)] + b[
            sub * (depth + ctx):(sub + 1) * (depth + ctx)]
        patch = [images[0, rows * (k * i + sub) + a, 8 * j + c, ch]
                 for a in range(rows) for c in range(8) for ch in range(3)]
        want[depth:] += np.asarray(patch) @ Wf + bf
        np.testing.assert_allclose(out[k * i + sub, j], want, rtol=1e-4, atol=1e-4)


def test_fine_band_pass_is_cell_mean_of_image_minus_gaussian_blur():
  """`fine_highpass_sigma` + `zero_init_head`: OpenCV's Gaussian blur (replicated border) is the
  independent twin of `highpass`; at init the depth logits are 0 and the context of lifted cell
  (row, col) is the fine embedding of the mean over its (8 / k) x 8 pixels of image - blur
  (loops over cells and pixels)."""
  import cv2
  from bevodom_jax.models.compact import CompactEncoder, highpass
  images = np.random.default_rng(2).normal(size=(2, 32, 48, 3)).astype(np.float32)
  sigma, k = 1.5, 4
  radius = int(round(3 * sigma))
  want = np.stack([[im[..., c] - cv2.GaussianBlur(im[..., c], (2 * radius + 1,) * 2, sigma,
                                                  borderType=cv2.BORDER_REPLICATE)
                    for c in range(3)] for im in images]).transpose(0, 2, 3, 1)
  np.testing.assert_allclose(np.asarray(jax.jit(highpass, static_argnums=1)(images, sigma)),
                             want, atol=1e-5)
  enc = CompactEncoder(8, 5, 3, "group", lift_rows=k, fine_highpass_sigma=sigma,
                       zero_init_head=True)
  variables = enc.init(jax.random.key(0), images, train=False)
  logits, context = enc.apply(variables, images, train=False)
  assert logits.shape == (2, 16, 6, 5) and not np.any(np.asarray(logits))
  Wf = np.asarray(variables["params"]["fine_patch"]["kernel"])  # [3, C]
  bf = np.asarray(variables["params"]["fine_patch"]["bias"])
  rows = 8 // k
  for b in range(2):
    for i in range(16):
      for j in range(6):
        mean = np.zeros(3)
        for a in range(rows):
          for c in range(8):
            mean += want[b, rows * i + a, 8 * j + c] / (rows * 8)
        np.testing.assert_allclose(np.asarray(context[b, i, j]), mean @ Wf + bf, rtol=1e-4,
                                   atol=1e-5)


def test_cpu_model_with_sub_rows_lifts_finer_rows():
  cfg = kitti_configs.get_config("cpu")  # the preset lifts 4 rows per feature row
  assert cfg.model.encoder.lift_rows == 4
  model = models.build_model(cfg.model)
  height, width = 64, 96
  K, cam_to_ego = _camera(1, (height, width))
  images = np.random.default_rng(0).normal(size=(1, 2, height, width, 3)).astype(np.float32)
  variables = model.init({"params": jax.random.key(0)}, images, K, cam_to_ego, train=False)
  _, aux = jax.jit(functools.partial(model.apply, train=False))(variables, images, K, cam_to_ego)
  assert aux["depth_probs"].shape == (1, 2, height // 2, width // 8, cfg.model.lss.num_depth_bins)
  with pytest.raises(ValueError, match="lift_rows"):
    bad = dataclasses.replace(cfg.model, encoder=dataclasses.replace(cfg.model.encoder,
                                                                      lift_rows=3))
    models.build_model(bad).init({"params": jax.random.key(0)}, images, K, cam_to_ego,
                                 train=False)
  with pytest.raises(ValueError, match="fine_highpass_sigma"):  # no fine embedding at k = 1
    bad = dataclasses.replace(cfg.model, encoder=dataclasses.replace(cfg.model.encoder,
                                                                      lift_rows=1,
                                                                      fine_highpass_sigma=3.0))
    models.build_model(bad).init({"params": jax.random.key(0)}, images, K, cam_to_ego,
                                 train=False)


def test_l2_feature_norm_gives_cosine_correlation():
  cfg = kitti_configs.get_config("smoke")
  m = cfg.model
  mcfg = dataclasses.replace(m, correlation=dataclasses.replace(
      m.correlation, feature_norm="l2", normalize=False))
  model = models.build_model(mcfg)
  height, width = cfg.data.image_hw
  K, cam_to_ego = _camera(1, (height, width))
  images = np.random.default_rng(1).normal(size=(1, 2, height, width, 3)).astype(np.float32)
  variables = model.init({"params": jax.random.key(0)}, images, K, cam_to_ego, train=False)
  _, aux = model.apply(variables, images, K, cam_to_ego, train=False)
  norms = np.linalg.norm(np.asarray(aux["bev"]), axis=-1)
  assert np.all((np.abs(norms - 1) < 1e-4) | (norms == 0)) and np.any(norms > 0)
  assert np.abs(np.asarray(aux["corr"])).max() <= 1 + 1e-4


@pytest.mark.parametrize("norm", ["centre", "centre_l2"])
def test_centred_bev_is_zero_mean_where_occupied_and_zero_elsewhere(norm):
  """With a BEV conv (which fills empty cells in), centring still leaves the cells no frustum
  point reached at exactly 0 and each channel's mean over the occupied cells at 0."""
  cfg = kitti_configs.get_config("smoke")
  m = cfg.model
  mcfg = dataclasses.replace(m, correlation=dataclasses.replace(
      m.correlation, feature_norm=norm, bev_conv_channels=6))
  model = models.build_model(mcfg)
  height, width = cfg.data.image_hw
  K, cam_to_ego = _camera(1, (height, width))
  images = np.random.default_rng(1).normal(size=(1, 2, height, width, 3)).astype(np.float32)
  variables = model.init({"params": jax.random.key(0)}, images, K, cam_to_ego, train=False)
  _, aux = model.apply(variables, images, K, cam_to_ego, train=False)
  probs, context = (aux[k].reshape(-1, *aux[k].shape[2:]) for k in ("depth_probs", "context"))
  bev, occupied = model.apply(variables, probs, context, np.repeat(K, 2, 0),
                              np.repeat(cam_to_ego, 2, 0), image_hw=(height, width), train=False,
                              method=model.to_bev)
  np.testing.assert_array_equal(np.asarray(bev), np.asarray(aux["bev"]).reshape(bev.shape))
  bev, occupied = np.asarray(bev)[0], np.asarray(occupied)[0, ..., 0] > 0
  assert 0.05 < occupied.mean() < 0.95
  assert not bev[~occupied].any()
  if norm == "centre":
    np.testing.assert_allclose(bev[occupied].mean(0), 0.0, atol=1e-5)
    assert bev[occupied].std() > 1e-3
  else:
    np.testing.assert_allclose(np.linalg.norm(bev[occupied], axis=-1), 1.0, atol=1e-4)
  # Gradients stay finite through the exact zeros of the empty cells (a norm's gradient at 0 is
  # NaN: centre_l2 trained to NaN before).
  K2, c2e2 = np.repeat(K, 2, 0), np.repeat(cam_to_ego, 2, 0)

  def total(params):
    b, _ = model.apply({**variables, "params": params}, probs, context, K2, c2e2,
                       image_hw=(height, width), train=False, method=model.to_bev)
    return jnp.sum(b) + jnp.sum(b * b)

  grads = jax.tree_util.tree_leaves(jax.jit(jax.grad(total))(variables["params"]))
  assert grads and all(np.isfinite(np.asarray(g)).all() for g in grads)


def test_pooled_matching_matches_loops():
  """`decoder.pooled_temperature`: the vote (mean per-cell softmax) and the softmax of the mean
  correlation over fully valid cells, against loops over cells and shifts."""
  from bevodom_jax.models.pose_decoder import pooled_matching
  rng = np.random.default_rng(3)
  corr = rng.normal(size=(2, 4, 5, 9)).astype(np.float32)
  valid = (rng.uniform(size=(2, 4, 5, 9)) > 0.1).astype(np.float32)
  T = 0.5
  got = np.asarray(jax.jit(pooled_matching, static_argnums=2)(corr, valid, T))
  for b in range(2):
    votes, total, mean = np.zeros(9), 0.0, np.zeros(9)
    for i in range(4):
      for j in range(5):
        if all(valid[b, i, j, k] > 0 for k in range(9)):
          e = [np.exp(corr[b, i, j, k] / T) for k in range(9)]
          votes += np.asarray(e) / sum(e)
          mean += corr[b, i, j].astype(np.float64)
          total += 1
    assert total > 0
    votes, mean = votes / total, mean / total
    soft = np.exp(mean / T) / np.exp(mean / T).sum()
    np.testing.assert_allclose(got[b], np.concatenate([votes, soft]), rtol=1e-4, atol=1e-6)
  # Wired into the cpu model: fc1 reads the flattened convs plus the 2 K pooled numbers.
  cfg = kitti_configs.get_config("cpu")
  mcfg = dataclasses.replace(cfg.model, decoder=dataclasses.replace(cfg.model.decoder,
                                                                      pooled_temperature=0.1))
  K, cam_to_ego = _camera(1, cfg.data.image_hw)
  images = jax.ShapeDtypeStruct((1, 2, *cfg.data.image_hw, 3), jnp.float32)
  shapes = jax.eval_shape(lambda im: models.build_model(mcfg).init(
      {"params": jax.random.key(0)}, im, K, cam_to_ego, train=False), images)
  plain = jax.eval_shape(lambda im: models.build_model(cfg.model).init(
      {"params": jax.random.key(0)}, im, K, cam_to_ego, train=False), images)
  k = (2 * cfg.model.correlation.max_shift + 1) ** 2
  assert (shapes["params"]["decoder"]["fc1"]["kernel"].shape[0]
          == plain["params"]["decoder"]["fc1"]["kernel"].shape[0] + 2 * k)



@pytest.mark.parametrize("scale", [1e-4, 0.1])
def test_identity_rotation_init_starts_near_the_identity_at_the_kernel_scale(scale):
  """decoder.identity_rotation_init: rot_fc2 bias (1, 0), kernel ~ N(0, scale / fan_in)."""
  from bevodom_jax.models.pose_decoder import PoseDecoder
  dec = PoseDecoder((8, 8), (1, 2), False, False, 64, 64, 4.0, identity_rotation_init=True,
                    rotation_kernel_scale=scale)
  corr = jnp.asarray(np.random.default_rng(0).normal(size=(4, 12, 16, 9)), jnp.float32)
  variables = dec.init(jax.random.key(0), corr, train=False)
  head = variables["params"]["rot_fc2"]
  np.testing.assert_array_equal(np.asarray(head["bias"]), [1.0, 0.0])
  kernel = np.asarray(head["kernel"])  # [64, 2]
  assert 0.6 < kernel.std() / np.sqrt(scale / 64) < 1.4
  pose = dec.apply(variables, corr, train=False)
  yaw = np.degrees(np.arctan2(pose["cossin"][:, 1], pose["cossin"][:, 0]))
  assert np.all(np.abs(yaw) < 45.0)
