"""EfficientNet-Lite0 trunk (models/efficientnet_lite.py) and its weights (bevodom_jax.pretrained):
depthwise conv and trunk parity against the NumPy twin (bevodom_jax/reference/efficientnet_lite.py,
which reads the torch state dict itself), the converter's key handling and errors, and the
weights landing in the compact encoder's trunk with frozen BatchNorm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import _train_testlib as lib
from bevodom_jax import config as config_lib
from bevodom_jax import models, pretrained
from bevodom_jax.models import efficientnet_lite as el
from bevodom_jax.reference import efficientnet_lite as ref
from bevodom_jax.train import sharding, step as train_lib

fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)

# The whole EfficientNet-Lite0 as the PyPI package's state dict has it: (kernel, stride, expand,
# in, out) per block, written out from the architecture's table (stages of 1, 2, 2, 3, 3, 4, 1).
LITE0 = ([(3, 1, 1, 32, 16)] + [(3, 2, 6, 16, 24), (3, 1, 6, 24, 24)]
         + [(5, 2, 6, 24, 40), (5, 1, 6, 40, 40)]
         + [(3, 2, 6, 40, 80)] + [(3, 1, 6, 80, 80)] * 2
         + [(5, 1, 6, 80, 112)] + [(5, 1, 6, 112, 112)] * 2
         + [(5, 2, 6, 112, 192)] + [(5, 1, 6, 192, 192)] * 3
         + [(3, 1, 6, 192, 320)])


def lite0_state(seed: int = 0) -> dict[str, np.ndarray]:
  """A random Lite0 state dict with the port's keys (BN statistics away from 0 / 1)."""
  rng = np.random.default_rng(seed)
  out = {}

  def conv(name, o, i, k):
    out[f"{name}.weight"] = (rng.normal(size=(o, i, k, k)) * np.sqrt(2.0 / (i * k * k))).astype(
        np.float32)

  def bn(name, c):
    out[f"{name}.weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
    out[f"{name}.bias"] = rng.normal(0.0, 0.1, c).astype(np.float32)
    out[f"{name}.running_mean"] = rng.normal(0.0, 0.2, c).astype(np.float32)
    out[f"{name}.running_var"] = rng.uniform(0.5, 2.0, c).astype(np.float32)
    out[f"{name}.num_batches_tracked"] = np.zeros((), np.float32)

  conv("_conv_stem", 32, 3, 3)
  bn("_bn0", 32)
  for b, (k, _, e, cin, cout) in enumerate(LITE0):
    p = f"_blocks.{b}"
    if e != 1:
      conv(f"{p}._expand_conv", cin * e, cin, 1)
      bn(f"{p}._bn0", cin * e)
    out[f"{p}._depthwise_conv.weight"] = rng.normal(0.0, 0.3, (cin * e, 1, k, k)).astype(
        np.float32)
    bn(f"{p}._bn1", cin * e)
    conv(f"{p}._project_conv", cout, cin * e, 1)
    bn(f"{p}._bn2", cout)
  conv("_conv_head", 1280, 320, 1)
  bn("_bn1", 1280)
  out["_fc.weight"] = np.zeros((1000, 1280), np.float32)
  out["_fc.bias"] = np.zeros((1000,), np.float32)
  return out


@pytest.mark.parametrize("lowering", ["xla", "explicit"])
@pytest.mark.parametrize("k, stride, hw", [(3, 1, (7, 9)), (3, 2, (8, 10)), (5, 2, (7, 12)),
                                           (5, 1, (6, 6))])
def test_depthwise_conv_matches_numpy_twin(lowering, k, stride, hw):
  rng = np.random.default_rng(k + stride)
  x = rng.normal(size=(2, *hw, 5)).astype(np.float32)
  w = rng.normal(size=(5, 1, k, k)).astype(np.float32)  # torch layout
  got = np.asarray(jax.jit(lambda x, w: el.depthwise_conv(x, w, stride, lowering))(
      x, jnp.asarray(w.transpose(2, 3, 1, 0))))
  want = np.stack([ref.conv2d(xi, w.astype(np.float64), stride, groups=5) for xi in x])
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_same_padding_is_tensorflows():
  assert el.same_padding(96, 3, 2) == (0, 1)  # even size, stride 2: the extra pixel after
  assert el.same_padding(24, 5, 2) == (1, 2)
  assert el.same_padding(7, 3, 2) == (1, 1)
  assert el.same_padding(10, 5, 1) == (2, 2)


@pytest.mark.parametrize("lowering", ["xla", "explicit"])
def test_converted_trunk_matches_numpy_twin(lowering):
  """Converted weights through the Flax trunk = the twin on the torch state dict itself."""
  state = lite0_state()
  variables, meta = pretrained.convert_state_dict(state)
  assert (meta["arch"], meta["base_width"]) == (el.NAME, 32)
  rgb = np.random.default_rng(3).uniform(0, 255, (2, 24, 40, 3))
  imagenet = (rgb / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
  got = np.asarray(jax.jit(lambda v, x: el.EfficientNetLiteTrunk(lowering).apply(
      v, x, train=False))(variables, jnp.asarray(imagenet, jnp.float32)))
  want = np.stack([ref.trunk(r, state) for r in rgb])
  assert got.shape == want.shape == (2, 3, 5, el.OUTPUT_CHANNELS)
  assert np.std(want) > 0.1
  err = np.max(np.abs(got - want)) / np.max(np.abs(want))
  assert err < 1e-5, err
  # Control: a depthwise kernel flipped in space (a layout slip) is far off.
  slip = jax.tree.map(lambda x: x, variables)
  dw = slip["params"]["block3_depthwise_conv"]["kernel"]
  slip["params"]["block3_depthwise_conv"]["kernel"] = dw[::-1, ::-1]
  bad = np.asarray(el.EfficientNetLiteTrunk(lowering).apply(slip, jnp.asarray(imagenet,
                                                                               jnp.float32),
                                                            train=False))
  assert np.max(np.abs(bad - want)) / np.max(np.abs(want)) > 1e-2


def test_conversion_keeps_the_trunk_and_drops_the_rest():
  variables, _ = pretrained.convert_state_dict(lite0_state())
  want = jax.eval_shape(lambda: el.EfficientNetLiteTrunk().init(
      jax.random.key(0), jnp.zeros((1, 32, 32, 3)), train=False))
  assert jax.tree.structure(want) == jax.tree.structure(variables)
  assert all(jax.tree.leaves(jax.tree.map(lambda w, v: w.shape == v.shape, want, variables)))
  assert "block4_project_conv" in variables["params"] and "block5_expand_conv" not in variables[
      "params"]


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.pop("_blocks.2._bn1.running_var"), "missing key '_blocks.2._bn1.running_var'"),
    (lambda s: s.update({"_blocks.3._depthwise_conv.weight": np.zeros((144, 1, 3, 3),
                                                                       np.float32)}),
     r"wrong shape of '_blocks.3._depthwise_conv.weight': \(144, 1, 3, 3\).*\(144, 1, 5, 5\)"),
    (lambda s: s.update({"_blocks.1._se_reduce.weight": np.zeros((4, 96, 1, 1), np.float32)}),
     "unknown key '_blocks.1._se_reduce.weight'"),
    (lambda s: s.update({"_blocks.x._bn0.weight": np.zeros((4,), np.float32)}),
     "unknown key '_blocks.x._bn0.weight'"),
])
def test_lite_conversion_errors_name_the_key(edit, message):
  state = lite0_state()
  edit(state)
  with pytest.raises(pretrained.PretrainedError, match=message):
    pretrained.convert_state_dict(state)


def test_lite_wrong_architecture():
  with pytest.raises(pretrained.PretrainedError, match="holds efficientnet_lite0 weights.*"
                                                       "expected resnet18"):
    pretrained.convert_state_dict(lite0_state(), arch="resnet18")


def _lite_config(*extra: str):
  return lib.test_config("model.encoder.backbone=compact", "model.encoder.output_stride=8",
                         "model.encoder.compact_trunk=efficientnet_lite0", "model.norm=group",
                         "train.batch_size=1", "train.ema_decay=0.9", *extra)


def test_train_state_gets_the_weights_and_freezing_holds_them(tmp_path):
  """create_train_state puts the weights into encoder/trunk (params, EMA, BN statistics); with
  freeze_bn the statistics stay as loaded, and train.freeze_backbone_steps=1 holds the trunk's
  weights for the first step while the encoder's head trains, then the trunk trains too."""
  variables, meta = pretrained.convert_state_dict(lite0_state())
  pretrained.save(variables, meta, str(tmp_path / "lite0"))
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  cfg = _lite_config(f"model.encoder.pretrained={tmp_path / 'lite0'}",
                     "model.encoder.freeze_bn=true", "train.freeze_backbone_steps=1")
  state = train_lib.create_train_state(cfg, mesh, train_lib.init_rngs(0)[0])
  host = lib.host_tree(state)
  lib.assert_trees_equal(host.params["encoder"]["trunk"], variables["params"], "params")
  lib.assert_trees_equal(host.ema_params["encoder"]["trunk"], variables["params"], "ema")
  lib.assert_trees_equal(host.batch_stats["encoder"]["trunk"], variables["batch_stats"], "stats")
  seen = lib.train_steps(cfg, mesh, state, 2)
  for after in seen:
    lib.assert_trees_equal(after.batch_stats["encoder"]["trunk"], variables["batch_stats"],
                           "frozen statistics")
  lib.assert_trees_equal(seen[0].params["encoder"]["trunk"], variables["params"], "frozen step")
  with pytest.raises(AssertionError):  # the rest of the encoder trains meanwhile
    lib.assert_trees_equal(seen[0].params["encoder"]["head"], host.params["encoder"]["head"],
                           "head")
  with pytest.raises(AssertionError):  # the second step moves the trunk
    lib.assert_trees_equal(seen[1].params["encoder"]["trunk"], variables["params"], "trains")


def test_lite_options_validated():
  model = models.build_model(_lite_config("model.encoder.compact_trunk=mobile").model)
  x = jnp.zeros((2, 2, 64, 192, 3))
  K = jnp.broadcast_to(jnp.asarray(lib.K_TEST), (2, 3, 3))
  cam = jnp.broadcast_to(jnp.asarray(lib.CAM_TO_EGO), (2, 4, 4))
  with pytest.raises(ValueError, match="model.encoder.compact_trunk"):
    jax.eval_shape(lambda: model.init(jax.random.key(0), x, K, cam, train=False))
  enc = config_lib.EncoderConfig(backbone="compact", pretrained="x")  # the basic trunk
  with pytest.raises(pretrained.PretrainedError, match="compact_trunk=efficientnet_lite0"):
    pretrained.load_backbone(enc)
  basic = lib.test_config("model.encoder.backbone=compact", "model.encoder.output_stride=8",
                          "train.freeze_backbone_steps=2")
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  with pytest.raises(ValueError, match="freeze_backbone_steps.*compact_trunk 'basic'"):
    train_lib.make_train_step(basic, mesh)
