"""`model.lowering`: the "explicit" forms compute what the plain "xla" ops compute.

Each form against an independent NumPy twin (loops), and the whole train loss and its gradients
of the `cpu` preset with "explicit" against "xla" at the preset's real shapes, under jit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevodom_jax import lowering, lss
from bevodom_jax.models import compact
from experiments.configs import kitti as presets


def test_resolve():
  assert lowering.resolve("xla") == "xla" and lowering.resolve("explicit") == "explicit"
  assert lowering.resolve("auto", "cpu") == lowering.FASTEST_LOWERING["cpu"]
  assert lowering.resolve("auto", "some-accelerator") == "xla"
  with pytest.raises(ValueError, match="model.lowering"):
    lowering.resolve("fast")


def _conv_loops(x, w, stride):
  """NumPy twin of a 1x1 conv (no padding) with `stride`."""
  batch, height, width, _ = x.shape
  out = np.zeros((batch, -(-height // stride), -(-width // stride), w.shape[-1]))
  for b in range(batch):
    for i in range(out.shape[1]):
      for j in range(out.shape[2]):
        out[b, i, j] = x[b, stride * i, stride * j] @ w[0, 0]
  return out


@pytest.mark.parametrize("stride", [1, 2])
def test_conv_1x1_is_a_gemm_over_the_pixels(stride):
  rng = np.random.default_rng(0)
  x = rng.normal(size=(2, 7, 9, 5)).astype(np.float32)
  w = rng.normal(size=(1, 1, 5, 6)).astype(np.float32)
  conv = lowering.conv_general_dilated("explicit")
  got = jax.jit(lambda x, w: conv(x, w, (stride, stride), ((0, 0), (0, 0)),
                                  dimension_numbers=("NHWC", "HWIO", "NHWC")))(x, w)
  np.testing.assert_allclose(np.asarray(got), _conv_loops(x, w, stride), rtol=1e-5, atol=1e-5)
  assert lowering.conv_general_dilated("xla") is None  # flax's own lax.conv_general_dilated


def test_conv_1x1_leaves_other_kernels_to_xla():
  rng = np.random.default_rng(1)
  x = rng.normal(size=(1, 6, 6, 3)).astype(np.float32)
  w = rng.normal(size=(3, 3, 3, 4)).astype(np.float32)
  args = ((1, 1), ((1, 1), (1, 1)))
  dn = ("NHWC", "HWIO", "NHWC")
  got = lowering.conv_general_dilated("explicit")(x, w, *args, dimension_numbers=dn)
  want = jax.lax.conv_general_dilated(x, w, *args, dimension_numbers=dn)
  np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def _edge_pad_grad_loops(g):
  """Gradient of the replicate pad by one pixel: each padded pixel's g goes to its clamped
  source pixel."""
  batch, height, width, chans = g.shape
  out = np.zeros((batch, height - 2, width - 2, chans))
  for i in range(height):
    for j in range(width):
      out[:, min(max(i - 1, 0), height - 3), min(max(j - 1, 0), width - 3)] += g[:, i, j]
  return out


@pytest.mark.parametrize("hw", [(1, 1), (1, 4), (5, 7)])
def test_edge_pad_values_and_gradient(hw):
  rng = np.random.default_rng(2)
  x = rng.normal(size=(2, *hw, 3)).astype(np.float32)
  g = rng.normal(size=(2, hw[0] + 2, hw[1] + 2, 3)).astype(np.float32)
  for form in ("xla", "explicit"):
    padded, vjp = jax.vjp(lambda x: lowering.edge_pad_1(x, form), x)
    np.testing.assert_array_equal(np.asarray(padded), np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)),
                                                             mode="edge"))
    np.testing.assert_allclose(np.asarray(jax.jit(vjp)(g)[0]), _edge_pad_grad_loops(g),
                               rtol=1e-6, atol=1e-6)


def _highpass_cell_means_loops(images, sigma, cell):
  """Blur with clamped taps, subtract, zero-pad to whole cells, average each cell (loops)."""
  radius = max(1, int(round(3 * sigma)))
  taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
  taps /= taps.sum()
  batch, height, width, chans = images.shape
  rows = np.zeros_like(images, np.float64)
  for i in range(height):
    for t, a in enumerate(range(-radius, radius + 1)):
      rows[:, i] += taps[t] * images[:, min(max(i + a, 0), height - 1)]
  blur = np.zeros_like(rows)
  for j in range(width):
    for t, a in enumerate(range(-radius, radius + 1)):
      blur[:, :, j] += taps[t] * rows[:, :, min(max(j + a, 0), width - 1)]
  hp = images - blur
  ph, pw = cell
  out = np.zeros((batch, -(-height // ph), -(-width // pw), chans))
  for i in range(out.shape[1]):
    for j in range(out.shape[2]):
      out[:, i, j] = hp[:, ph * i: ph * i + ph, pw * j: pw * j + pw].sum((1, 2)) / (ph * pw)
  return out


@pytest.mark.parametrize("hw,cell", [((16, 40), (2, 8)), ((13, 21), (2, 8)), ((12, 12), (4, 3))])
@pytest.mark.parametrize("form", ["xla", "explicit"])
def test_highpass_cell_means(hw, cell, form):
  images = np.random.default_rng(3).normal(size=(2, *hw, 3)).astype(np.float32)
  got = jax.jit(lambda im: compact.highpass_cell_means(im, 1.5, cell, form))(images)
  np.testing.assert_allclose(np.asarray(got), _highpass_cell_means_loops(images, 1.5, cell),
                             rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_bev_cell_ids_forms_agree(name):
  """The ray form of the frustum points gives the same cells as the matmul form, on the
  preset's rig and on one rotated by 1.3 deg about each axis (no exact zeros in R)."""
  from bevodom_jax.bench import benchmark as bench
  cfg = presets.get_config(name)
  _, K, cam_to_ego = bench.model_inputs(cfg.data, 2)
  a, b, c = np.deg2rad(1.3), np.deg2rad(-1.3), np.deg2rad(1.3)
  rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
  ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
  rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
  tilted = np.array(cam_to_ego)
  tilted[1, :3, :3] = (rz @ ry @ rx @ tilted[1, :3, :3]).astype(np.float32)
  kw = dict(image_hw=cfg.data.image_hw, stride=cfg.model.encoder.lift_stride,
            lss_cfg=cfg.model.lss, halo=cfg.model.correlation.max_shift)
  ids = {form: np.asarray(jax.jit(lambda K, T, form=form: lss.bev_cell_ids(
      K, T, lowering=form, **kw))(K, tilted)) for form in ("xla", "explicit")}
  kept = ids["xla"] != ids["xla"].max()
  assert kept.mean() > 0.05  # the test sees real cells, not only discarded points
  mismatch = np.mean(ids["xla"] != ids["explicit"])
  assert mismatch <= 1e-4, mismatch  # only points within float rounding of a border may move


def test_cpu_train_loss_and_gradients_match_xla_lowering():
  """The `cpu` preset's network at its real image size: loss, pose, correlation and every
  parameter gradient of "explicit" equal those of "xla" under jit (float rounding apart;
  gradients compared on the scale of the largest one, since some, e.g. the BEV norm's bias
  before the per-map centring, are zero up to rounding).

  One pass: the refinement's decoder is the same code as the first one, and its gradient is not
  a lowering check at this tolerance: it resamples frame t+1 under the first estimate, and a
  1e-6 relative change of the encoder's weights alone (one lowering) moved it by 7.7e-3, 58 x the
  atol below (the first decoder's: 1e-5)."""
  from bevodom_jax import models
  from bevodom_jax.bench import benchmark as bench
  cfg = presets.get_config("cpu")
  one_pass = dataclasses.replace(cfg.model, decoder=dataclasses.replace(cfg.model.decoder,
                                                                        refine=False))
  images, K, cam_to_ego = (jnp.asarray(x) for x in bench.model_inputs(cfg.data, 2))
  results = {}
  for form in ("xla", "explicit"):
    model = models.build_model(dataclasses.replace(one_pass, lowering=form))
    variables = jax.jit(lambda key: model.init(key, images, K, cam_to_ego, train=False))(
        jax.random.key(0))
    # Non-zero heads (the preset zero-initialises some), so that every path carries signal.
    leaves, tree = jax.tree.flatten(variables["params"])
    keys = jax.random.split(jax.random.key(1), len(leaves))
    params = jax.tree.unflatten(tree, [p + 0.02 * jax.random.normal(k, p.shape)
                                       for p, k in zip(leaves, keys)])

    def loss(params, model=model, variables=variables):
      (pose, aux), _ = model.apply({**variables, "params": params}, images, K, cam_to_ego,
                                   train=True, mutable=["batch_stats"])
      value = (jnp.sum(jnp.abs(pose["xy"])) + jnp.sum(pose["cossin"][:, 1])
               + 1e-3 * jnp.sum(aux["corr"] ** 2))
      return value, (pose, aux["corr"])

    (value, (pose, corr)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    results[form] = (value, pose, corr, grads)
  (v0, p0, c0, g0), (v1, p1, c1, g1) = results["xla"], results["explicit"]
  np.testing.assert_allclose(float(v1), float(v0), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(p1["xy"]), np.asarray(p0["xy"]), rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(np.asarray(c1), np.asarray(c0), rtol=1e-4, atol=1e-5)
  scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(g0))
  assert scale > 0
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g0), jax.tree.leaves(g1)):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-3, atol=1e-5 * scale,
                               err_msg=jax.tree_util.keystr(path))


def _replicate_conv_loops(x, w):
  """3x3 conv (cross-correlation, HWIO) of x replicate-padded by one pixel: clamped indices."""
  batch, height, width, _ = x.shape
  out = np.zeros((batch, height, width, w.shape[-1]))
  for i in range(height):
    for j in range(width):
      for a in range(3):
        for c in range(3):
          src = x[:, min(max(i + a - 1, 0), height - 1), min(max(j + c - 1, 0), width - 1)]
          out[:, i, j] += src @ w[a, c]
  return out


def _replicate_conv_grads_loops(x, w, g):
  """Gradients of `_replicate_conv_loops` for the output cotangent g: every output pixel sends
  g @ w^T to the (clamped) input pixel it read, and src^T g to the kernel tap."""
  batch, height, width, _ = x.shape
  dx, dw = np.zeros(x.shape), np.zeros(w.shape)
  for i in range(height):
    for j in range(width):
      for a in range(3):
        for c in range(3):
          si, sj = min(max(i + a - 1, 0), height - 1), min(max(j + c - 1, 0), width - 1)
          dx[:, si, sj] += g[:, i, j] @ w[a, c].T
          dw[a, c] += x[:, si, sj].T @ g[:, i, j]
  return dx, dw


@pytest.mark.parametrize("hw", [(3, 3), (4, 7), (9, 5)])
def test_conv_replicate_padded(hw):
  rng = np.random.default_rng(4)
  x = rng.normal(size=(2, *hw, 5)).astype(np.float32)
  w = rng.normal(size=(3, 3, 5, 4)).astype(np.float32)
  conv = lambda x, w: lowering.conv_replicate_padded(
      x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
  np.testing.assert_allclose(np.asarray(jax.jit(conv)(x, w)), _replicate_conv_loops(x, w),
                             rtol=1e-5, atol=1e-5)
  # Its hand-written backward against the loops' gradients, under jit.
  g = rng.normal(size=(2, *hw, 4)).astype(np.float32)
  got = jax.jit(lambda x, w, g: jax.vjp(conv, x, w)[1](g))(x, w, g)
  for got_one, want in zip(got, _replicate_conv_grads_loops(x, w, g)):
    np.testing.assert_allclose(np.asarray(got_one), want, rtol=1e-4, atol=1e-4)
  with pytest.raises(ValueError, match="conv_replicate_padded"):
    lowering.conv_replicate_padded(x, w, (2, 2), ((1, 1), (1, 1)),
                                   dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _group_norm_loops(x, scale, bias, groups, eps):
  """GroupNorm per example and group: mean and (biased) variance over the pixels and the
  group's channels, in float64."""
  x = x.astype(np.float64)
  out = np.zeros_like(x)
  size = x.shape[-1] // groups
  for n in range(x.shape[0]):
    for k in range(groups):
      part = x[n, ..., k * size:(k + 1) * size]
      mean = part.sum() / part.size
      var = ((part - mean) ** 2).sum() / part.size
      out[n, ..., k * size:(k + 1) * size] = (part - mean) / np.sqrt(var + eps)
  return out * scale + bias


@pytest.mark.parametrize("shape, groups", [((2, 5, 7, 16), 8), ((3, 4, 6, 12), 4),
                                           ((2, 9, 32), 8)])
def test_group_norm(shape, groups):
  rng = np.random.default_rng(5)
  x = (3.0 * rng.normal(size=shape) + 1.5).astype(np.float32)  # a mean, so E[x^2] - m^2 is tested
  scale = rng.normal(size=shape[-1]).astype(np.float32)
  bias = rng.normal(size=shape[-1]).astype(np.float32)
  got = jax.jit(lowering.group_norm, static_argnums=(3, 4))(x, scale, bias, groups, 1e-5)
  np.testing.assert_allclose(np.asarray(got), _group_norm_loops(x, scale, bias, groups, 1e-5),
                             rtol=1e-4, atol=1e-4)
  with pytest.raises(ValueError, match="group_norm"):
    lowering.group_norm(x, scale, bias, 5, 1e-5)


def test_group_norm_module_matches_flax():
  """The "explicit" GroupNorm module: flax's parameters (names, shapes, init) and its values and
  gradients under jit, on the 24 x 80 x 32 map of the `cpu` encoder."""
  import flax.linen as nn
  from bevodom_jax.models import resnet
  rng = np.random.default_rng(6)
  x = jnp.asarray((2.0 * rng.normal(size=(4, 24, 80, 32)) - 1.0).astype(np.float32))
  ours, theirs = resnet.GroupNorm(num_groups=8), nn.GroupNorm(num_groups=8, epsilon=resnet.BN_EPS)
  v_ours, v_theirs = ours.init(jax.random.key(0), x), theirs.init(jax.random.key(0), x)
  assert jax.tree.map(np.shape, v_ours) == jax.tree.map(np.shape, v_theirs)
  params = {"params": {"scale": jnp.linspace(0.5, 1.5, 32), "bias": jnp.linspace(-1.0, 1.0, 32)}}
  weight = jnp.asarray(rng.normal(size=x.shape).astype(np.float32))
  grads = [jax.jit(jax.grad(lambda v, x, m=m: jnp.sum(jnp.tanh(m.apply(v, x)) * weight),
                            argnums=(0, 1)))(params, x) for m in (ours, theirs)]
  np.testing.assert_allclose(np.asarray(ours.apply(params, x)), np.asarray(theirs.apply(params, x)),
                             rtol=1e-5, atol=1e-5)
  for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
