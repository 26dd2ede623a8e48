"""ImageNet backbones (bevodom_jax.pretrained): conversion parity against a PyTorch forward of the
same weights, the layout of safetensors files, each conversion error, the CLI, the run cache,
loading into the train state, ImageNet normalisation, `freeze_bn` and `freeze_backbone_steps`.

The torch reference is a plain-torch ResNet written here with torchvision's module layout and
key names (torchvision itself cannot be installed beside torch 2.13); its keys are checked
against an independent list (`tv_shapes`) by `load_state_dict(strict=True)`.
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import _train_testlib as lib
from bevodom_jax import config as config_lib
from bevodom_jax import models, pretrained
from bevodom_jax.models.resnet import ResNet
from bevodom_jax.train import sharding, step as train_lib

fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)

ARCHS = {"resnet18": ("basic", (2, 2, 2, 2)), "resnet34": ("basic", (3, 4, 6, 3)),
         "resnet50": ("bottleneck", (3, 4, 6, 3))}
# Parity tolerance: max |flax - torch| <= RTOL * max |torch| per stage, fp32 on both sides. The
# two backends sum each conv's products in different orders (XLA vs oneDNN), ~1e-7 relative per
# op; through ResNet-50's 53 convs the measured worst is 1.8e-6 (C5; docs/pretrained.md). 2e-5
# leaves 10x for other CPUs and XLA versions and is far below what a layout slip gives (a
# transposed kernel, the stride on the wrong conv: O(1) relative, see the control).
RTOL = 2e-5
HW = (64, 96)


def tv_shapes(arch: str) -> dict[str, tuple]:
  """torchvision's `resnet{18,34,50}().state_dict()` keys and shapes, written out by hand."""
  kind, blocks = ARCHS[arch]
  out = {}

  def conv(name, o, i, k):
    out[f"{name}.weight"] = (o, i, k, k)

  def bn(name, c):
    for leaf in ("weight", "bias", "running_mean", "running_var"):
      out[f"{name}.{leaf}"] = (c,)
    out[f"{name}.num_batches_tracked"] = ()

  conv("conv1", 64, 3, 7)
  bn("bn1", 64)
  inplanes = 64
  for s, n in enumerate(blocks):
    planes = 64 * 2**s
    for b in range(n):
      p = f"layer{s + 1}.{b}"
      if kind == "basic":
        conv(f"{p}.conv1", planes, inplanes, 3), bn(f"{p}.bn1", planes)
        conv(f"{p}.conv2", planes, planes, 3), bn(f"{p}.bn2", planes)
        width = planes
      else:
        conv(f"{p}.conv1", planes, inplanes, 1), bn(f"{p}.bn1", planes)
        conv(f"{p}.conv2", planes, planes, 3), bn(f"{p}.bn2", planes)
        conv(f"{p}.conv3", 4 * planes, planes, 1), bn(f"{p}.bn3", 4 * planes)
        width = 4 * planes
      if b == 0 and (s > 0 or inplanes != width):
        conv(f"{p}.downsample.0", width, inplanes, 1), bn(f"{p}.downsample.1", width)
      inplanes = width
  out["fc.weight"], out["fc.bias"] = (1000, inplanes), (1000,)
  return out


def random_state(arch: str, seed: int = 0) -> dict[str, np.ndarray]:
  """Random weights and random BN running statistics (so eval-mode BN is not the identity)."""
  rng = np.random.default_rng(seed)
  out = {}
  for key, shape in tv_shapes(arch).items():
    leaf = key.rsplit(".", 1)[1]
    if leaf == "num_batches_tracked":
      out[key] = np.array(7, np.int64)
    elif len(shape) == 4:  # He fan-out, as torchvision initialises
      out[key] = rng.normal(0, np.sqrt(2.0 / (shape[0] * shape[2] * shape[3])), shape)
    elif leaf == "weight" and not key.startswith("fc"):
      out[key] = rng.uniform(0.5, 1.5, shape)
    elif leaf == "running_var":
      out[key] = rng.uniform(0.5, 2.0, shape)
    else:
      out[key] = rng.normal(0, 0.1, shape)
    out[key] = out[key].astype(np.float32) if out[key].dtype == np.float64 else out[key]
  return out


def torch_resnet(arch: str, v1_stride: bool = False):
  """torchvision's ResNet in plain torch (same module names); forward -> (C2, C3, C4, C5).
  `v1_stride`: the bottleneck's stride on its first 1x1 (ResNet v1), for the control."""
  import torch
  from torch import nn

  class Basic(nn.Module):
    def __init__(self, inplanes, planes, stride, downsample):
      super().__init__()
      self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
      self.bn1 = nn.BatchNorm2d(planes)
      self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
      self.bn2 = nn.BatchNorm2d(planes)
      self.relu = nn.ReLU()
      self.downsample = downsample

    def forward(self, x):
      y = self.relu(self.bn1(self.conv1(x)))
      y = self.bn2(self.conv2(y))
      return self.relu(y + (x if self.downsample is None else self.downsample(x)))

  class Bottleneck(nn.Module):
    def __init__(self, inplanes, planes, stride, downsample):
      super().__init__()
      s1, s3 = (stride, 1) if v1_stride else (1, stride)
      self.conv1 = nn.Conv2d(inplanes, planes, 1, s1, bias=False)
      self.bn1 = nn.BatchNorm2d(planes)
      self.conv2 = nn.Conv2d(planes, planes, 3, s3, 1, bias=False)
      self.bn2 = nn.BatchNorm2d(planes)
      self.conv3 = nn.Conv2d(planes, 4 * planes, 1, bias=False)
      self.bn3 = nn.BatchNorm2d(4 * planes)
      self.relu = nn.ReLU()
      self.downsample = downsample

    def forward(self, x):
      y = self.relu(self.bn1(self.conv1(x)))
      y = self.relu(self.bn2(self.conv2(y)))
      y = self.bn3(self.conv3(y))
      return self.relu(y + (x if self.downsample is None else self.downsample(x)))

  class Net(nn.Module):
    def __init__(self):
      super().__init__()
      kind, blocks = ARCHS[arch]
      block, expansion = (Basic, 1) if kind == "basic" else (Bottleneck, 4)
      self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
      self.bn1 = nn.BatchNorm2d(64)
      self.relu = nn.ReLU()
      self.maxpool = nn.MaxPool2d(3, 2, 1)
      inplanes = 64
      for s, n in enumerate(blocks):
        planes, stride = 64 * 2**s, 1 if s == 0 else 2
        layers = []
        for b in range(n):
          down = None
          if b == 0 and (stride != 1 or inplanes != planes * expansion):
            down = nn.Sequential(nn.Conv2d(inplanes, planes * expansion, 1, stride, bias=False),
                                 nn.BatchNorm2d(planes * expansion))
          layers.append(block(inplanes, planes, stride if b == 0 else 1, down))
          inplanes = planes * expansion
        setattr(self, f"layer{s + 1}", nn.Sequential(*layers))
      self.avgpool = nn.AdaptiveAvgPool2d(1)
      self.fc = nn.Linear(inplanes, 1000)

    def forward(self, x):
      x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
      outs = []
      for s in range(1, 5):
        x = getattr(self, f"layer{s}")(x)
        outs.append(x)
      return outs

  net = Net()
  state = {k: torch.from_numpy(np.asarray(v)) for k, v in random_state(arch).items()}
  net.load_state_dict(state, strict=True)  # tv_shapes and this module agree key for key
  return net.eval()


def _flax_levels(arch: str, variables, x: np.ndarray):
  fn = jax.jit(lambda v, x: ResNet(arch, 64).apply(v, x, train=False))
  return [np.asarray(c) for c in fn(variables, jnp.asarray(x))]


def _rel_err(a, b) -> float:
  return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("arch", ["resnet18", "resnet50"])
def test_converted_backbone_matches_torch_forward(arch, tmp_path):
  torch = pytest.importorskip("torch")
  net = torch_resnet(arch)
  torch.save(net.state_dict(), tmp_path / "weights.pth")
  out = str(tmp_path / "converted")
  meta = pretrained.convert(str(tmp_path / "weights.pth"), out)
  assert (meta["arch"], meta["base_width"]) == (arch, 64)
  variables, _ = pretrained.load(out)

  x = np.random.default_rng(1).normal(size=(2, 3, *HW)).astype(np.float32)  # NCHW
  with torch.no_grad():
    ref = [t.numpy().transpose(0, 2, 3, 1) for t in net(torch.from_numpy(x))]
  got = _flax_levels(arch, variables, x.transpose(0, 2, 3, 1))
  for k, (g, r) in enumerate(zip(got, ref)):
    assert g.shape == r.shape, (f"C{k + 2}", g.shape, r.shape)
    assert np.std(r) > 1e-3, f"C{k + 2} is degenerate"
    err = _rel_err(g, r)
    print(f"{arch} C{k + 2} {g.shape}: max|diff| / max|torch| = {err:.2e}")
    assert err <= RTOL, f"{arch} C{k + 2}: relative error {err:.2e} > {RTOL}"
  if arch == "resnet50":
    # Control: ResNet v1 (stride on the 1x1) with the same weights differs far beyond RTOL,
    # so the comparison above does see a layout slip.
    v1 = torch_resnet(arch, v1_stride=True)
    with torch.no_grad():
      c3 = v1(torch.from_numpy(x))[1].numpy().transpose(0, 2, 3, 1)
    assert _rel_err(got[1], c3) > 100 * RTOL


def test_safetensors_layout(tmp_path):
  """A timm/hub safetensors file converts to HWIO kernels and batch_stats, value for value."""
  from safetensors.numpy import save_file

  state = random_state("resnet18")
  save_file(state, str(tmp_path / "model.safetensors"))
  pretrained.convert(str(tmp_path / "model.safetensors"), str(tmp_path / "out"))
  variables, meta = pretrained.load(str(tmp_path / "out"))
  assert meta["arch"] == "resnet18" and meta["source"] == "model.safetensors"
  p, bs = variables["params"], variables["batch_stats"]
  np.testing.assert_array_equal(p["stem_conv"]["kernel"],
                                state["conv1.weight"].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(p["layer2_0"]["downsample_conv"]["kernel"],
                                state["layer2.0.downsample.0.weight"].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(p["layer3_1"]["bn2"]["scale"], state["layer3.1.bn2.weight"])
  np.testing.assert_array_equal(bs["layer4_0"]["downsample_bn"]["var"],
                                state["layer4.0.downsample.1.running_var"])
  np.testing.assert_array_equal(bs["stem_bn"]["mean"], state["bn1.running_mean"])
  # Every leaf of the Flax ResNet-18 is there with its shape, nothing else.
  want = jax.eval_shape(lambda: ResNet("resnet18", 64).init(
      jax.random.key(0), jnp.zeros((1, *HW, 3)), train=False))
  assert jax.tree.structure(want) == jax.tree.structure(variables)
  assert jax.tree.map(lambda w, v: w.shape == v.shape, want, variables) == jax.tree.map(
      lambda _: True, want)


def test_prefixed_and_nested_torch_checkpoints(tmp_path):
  torch = pytest.importorskip("torch")
  state = {f"module.{k}": torch.from_numpy(np.asarray(v)) for k, v in
           random_state("resnet18").items()}
  torch.save({"state_dict": state, "epoch": 3}, tmp_path / "ckpt.pth")
  meta = pretrained.convert(str(tmp_path / "ckpt.pth"), str(tmp_path / "out"))
  assert meta["arch"] == "resnet18"


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.update({"layer1.0.extra.weight": np.zeros((1,), np.float32)}),
     "unknown key 'layer1.0.extra.weight'"),
    (lambda s: s.pop("layer3.1.bn2.running_var"), "missing key 'layer3.1.bn2.running_var'"),
    (lambda s: s.update({"layer2.0.conv1.weight": np.zeros((128, 64, 3, 1), np.float32)}),
     r"wrong shape of 'layer2.0.conv1.weight': \(128, 64, 3, 1\).*\(128, 64, 3, 3\)"),
    (lambda s: s.update({"conv1.0.weight": s.pop("conv1.weight")}), "unknown key 'conv1.0.weight'"),
])
def test_conversion_errors_name_the_key(edit, message):
  state = random_state("resnet18")
  edit(state)
  with pytest.raises(pretrained.PretrainedError, match=message):
    pretrained.convert_state_dict(state)


def test_wrong_architecture(tmp_path):
  state = random_state("resnet50")
  with pytest.raises(pretrained.PretrainedError,
                     match="wrong architecture: the file holds resnet50.*expected resnet18"):
    pretrained.convert_state_dict(state, "resnet18")
  # A converted resnet50 folder given to a resnet18 model; and a base width that is not 64.
  pretrained.save(*pretrained.convert_state_dict(state), str(tmp_path / "r50"))
  enc = config_lib.EncoderConfig(backbone="resnet18", base_width=64, pretrained=str(
      tmp_path / "r50"))
  with pytest.raises(pretrained.PretrainedError,
                     match="model.encoder.backbone=resnet18 but .* holds resnet50"):
    pretrained.load_backbone(enc)
  enc = config_lib.EncoderConfig(backbone="resnet50", base_width=16, pretrained=str(
      tmp_path / "r50"))
  with pytest.raises(pretrained.PretrainedError, match="model.encoder.base_width=16"):
    pretrained.load_backbone(enc)


def _cli(*args: str, cwd) -> subprocess.CompletedProcess:
  env = dict(os.environ, PYTHONPATH=lib.ROOT)
  return subprocess.run([sys.executable, "-m", "bevodom_jax.pretrained", *args], cwd=cwd,
                        env=env, capture_output=True, text=True, timeout=300)


def test_cli_errors_exit_nonzero_without_traceback(tmp_path):
  from safetensors.numpy import save_file

  state = random_state("resnet18")
  state["layer1.0.extra.weight"] = np.zeros((1,), np.float32)
  save_file(state, str(tmp_path / "bad.safetensors"))
  for src, message in (("bad.safetensors", "unknown key 'layer1.0.extra.weight'"),
                       ("absent.pth", "no such file")):
    out = _cli("convert", src, "out", cwd=tmp_path)
    assert out.returncode != 0 and message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
  assert not os.path.exists(tmp_path / "out")
  del state["layer1.0.extra.weight"]
  save_file(state, str(tmp_path / "good.safetensors"))
  out = _cli("convert", "good.safetensors", "out", "--arch", "resnet50", cwd=tmp_path)
  assert out.returncode != 0 and "wrong architecture" in out.stderr, out.stderr
  out = _cli("convert", "good.safetensors", "out", cwd=tmp_path)
  assert out.returncode == 0, out.stderr
  assert os.path.isfile(tmp_path / "out" / "meta.json")


def test_import_pulls_neither_torch_nor_tensorflow(tmp_path):
  """Importing the loader (and the train step that calls it) imports no torch; torch comes in
  only when a .pth is converted."""
  code = ("import sys, bevodom_jax.pretrained, bevodom_jax.train.step\n"
          "bad = [m for m in ('torch', 'tensorflow') if m in sys.modules]\n"
          "assert not bad, bad")
  out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                       text=True, env=dict(os.environ, PYTHONPATH=lib.ROOT), timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]


def test_original_file_is_converted_once_into_the_cache(tmp_path, monkeypatch):
  from safetensors.numpy import save_file

  save_file(random_state("resnet18"), str(tmp_path / "resnet18.safetensors"))
  monkeypatch.setenv("BEVODOM_CACHE", str(tmp_path / "cache"))
  first = pretrained.resolve(str(tmp_path / "resnet18.safetensors"))
  assert first.startswith(str(tmp_path / "cache" / "pretrained" / "resnet18-"))
  stamp = os.stat(os.path.join(first, "meta.json")).st_mtime_ns
  assert pretrained.resolve(str(tmp_path / "resnet18.safetensors")) == first
  assert os.stat(os.path.join(first, "meta.json")).st_mtime_ns == stamp  # not converted again
  assert not [n for n in os.listdir(os.path.dirname(first)) if n.startswith(".")]  # no temps


def test_train_state_gets_the_weights(tmp_path):
  """create_train_state replaces the backbone's params, EMA and BN statistics, nothing else."""
  variables, meta = pretrained.convert_state_dict(random_state("resnet18"))
  pretrained.save(variables, meta, str(tmp_path / "r18"))
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  base = ("model.encoder.base_width=64", "train.batch_size=1", "train.ema_decay=0.9")
  rng = train_lib.init_rngs(0)[0]
  plain = lib.host_tree(train_lib.create_train_state(lib.test_config(*base), mesh, rng))
  cfg = lib.test_config(*base, f"model.encoder.pretrained={tmp_path / 'r18'}")
  state = lib.host_tree(train_lib.create_train_state(cfg, mesh, rng))
  lib.assert_trees_equal(state.params["backbone"], variables["params"], "params")
  lib.assert_trees_equal(state.ema_params["backbone"], variables["params"], "ema")
  lib.assert_trees_equal(state.batch_stats["backbone"], variables["batch_stats"], "batch_stats")
  lib.assert_trees_equal(state.params["neck"], plain.params["neck"], "neck")
  lib.assert_trees_equal(state.opt_state, plain.opt_state, "opt_state")


def test_images_get_torchvision_normalisation():
  """The input pipeline's normalisation is the one torchvision's ImageNet weights expect."""
  from bevodom_jax.data import input_pipeline

  u8 = np.random.default_rng(0).integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)
  want = (u8 / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
  np.testing.assert_allclose(np.asarray(input_pipeline.normalize_images(u8)), want, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Freezing.


def _capture_backbone(model, variables, images, K, cam, train):
  _, new = model.apply(variables, images, K, cam, train=train, rngs={"dropout": jax.random.key(0)},
                       mutable=["batch_stats", "intermediates"],
                       capture_intermediates=lambda m, _: m.name == "backbone")
  return new["intermediates"]["backbone"]["__call__"][0], new["batch_stats"]


def test_freeze_bn_uses_and_keeps_running_statistics():
  cfg = lib.test_config("train.batch_size=1")
  batch = lib.synthetic_batch(cfg, 0)
  args = (batch["images"], batch["K"], batch["cam_to_ego"])
  model = models.build_model(cfg.model)
  variables = jax.jit(lambda: model.init(jax.random.key(0), *args, train=False))()
  # Random running statistics, far from the batch's, so that using them shows.
  leaves, tree = jax.tree.flatten(variables["batch_stats"]["backbone"])
  noise = np.random.default_rng(0)
  moved = [np.asarray(x) + noise.uniform(0.5, 1.0, x.shape).astype(np.float32) for x in leaves]
  variables = dict(variables, batch_stats=dict(variables["batch_stats"],
                                               backbone=jax.tree.unflatten(tree, moved)))
  frozen = models.build_model(config_lib.replace(cfg, "model.encoder.freeze_bn", True).model)
  c_eval, _ = _capture_backbone(model, variables, *args, train=False)
  c_frozen, bs_frozen = _capture_backbone(frozen, variables, *args, train=True)
  c_train, bs_train = _capture_backbone(model, variables, *args, train=True)
  for a, b in zip(c_frozen, c_eval):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
  lib.assert_trees_equal(bs_frozen["backbone"], variables["batch_stats"]["backbone"], "frozen")
  # Control: without freeze_bn training BN normalises with the batch and moves the statistics.
  assert not np.allclose(np.asarray(c_train[-1]), np.asarray(c_eval[-1]), atol=1e-3)
  with pytest.raises(AssertionError):
    lib.assert_trees_equal(bs_train["backbone"], variables["batch_stats"]["backbone"], "train")
  # The rest of the model's BN still updates under freeze_bn.
  with pytest.raises(AssertionError):
    lib.assert_trees_equal(bs_frozen["neck"], variables["batch_stats"]["neck"], "neck")


def test_freeze_backbone_steps_then_train():
  cfg = lib.test_config("train.batch_size=1", "train.freeze_backbone_steps=2",
                        "model.encoder.freeze_bn=true", "train.step_form=jit")
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  state = train_lib.create_train_state(cfg, mesh, train_lib.init_rngs(0)[0])
  first = lib.host_tree(state)
  seen = lib.train_steps(cfg, mesh, state, 3)
  for s in seen[:2]:  # frozen: the backbone holds still while the rest trains
    lib.assert_trees_equal(s.params["backbone"], first.params["backbone"], "frozen backbone")
    with pytest.raises(AssertionError):
      lib.assert_trees_equal(s.params["neck"], first.params["neck"], "neck")
  with pytest.raises(AssertionError):  # step 3: it moves
    lib.assert_trees_equal(seen[2].params["backbone"], first.params["backbone"], "backbone")
  for s in seen:  # freeze_bn: the backbone's statistics never move
    lib.assert_trees_equal(s.batch_stats["backbone"], first.batch_stats["backbone"], "bn stats")


def test_freeze_options_validated():
  cfg = lib.test_config("train.freeze_backbone_steps=-1")
  with pytest.raises(ValueError, match="train.freeze_backbone_steps"):
    train_lib.make_optimizer(cfg.train)
  enc = config_lib.EncoderConfig(backbone="compact", pretrained="x")
  with pytest.raises(pretrained.PretrainedError, match="needs a ResNet backbone"):
    pretrained.load_backbone(enc)


def test_experiment_reports_bad_weights_without_traceback(monkeypatch, capsys):
  """A PretrainedError raised while the run builds its state ends the CLI with exit 2 and one
  line, as other bad input does."""
  from experiments import kitti as kitti_main

  def bad_run(*args, **kwargs):
    raise pretrained.PretrainedError("missing key 'layer1.0.conv1.weight'")

  monkeypatch.setattr(kitti_main, "run", bad_run)
  assert kitti_main.main(["--config", "smoke"]) == 2
  assert "error: missing key 'layer1.0.conv1.weight'" in capsys.readouterr().err
