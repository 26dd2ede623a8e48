"""Pose decoder (docs/reference.md §5.1 reconstruction of the v1 "CNNs + MLPs" head).

    corr [B, X, Y, K] -> [input BN] -> convs 3x3 (replicate padding, strides conv_strides,
    N + LeakyReLU(0.01) if use_batchnorm else ReLU; N = BatchNorm, or GroupNorm for
    norm="group") -> flatten -> Dense(mlp_width) LeakyReLU
    -> trans head: Dense(head_width) LeakyReLU Dense(2) -> tanh * max_dist_m         -> xy
    -> rot head:   Dense(head_width) LeakyReLU Dense(2) -> tanh -> L2-normalise      -> cossin

The output is T_{t+1<-t} (the GT convention): R = [[c, -s], [s, c]], t = (x, y).
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevodom_jax import lowering as lowering_lib
from bevodom_jax.models.resnet import norm_layer

# torch F.normalize eps.
NORMALIZE_EPS = 1e-12


def postprocess_heads(xy_raw: jax.Array, rot_raw: jax.Array, max_dist_m: float) -> dict:
  """Raw head outputs f32[B, 2] each -> {"xy": tanh * max_dist_m, "cossin": unit tanh}."""
  xy = jnp.tanh(xy_raw.astype(jnp.float32)) * max_dist_m
  rot = jnp.tanh(rot_raw.astype(jnp.float32))
  norm = jnp.sqrt(jnp.sum(rot * rot, axis=-1, keepdims=True))
  return {"xy": xy, "cossin": rot / jnp.maximum(norm, NORMALIZE_EPS)}


def pose_matrix(pose: dict) -> jax.Array:
  """{"xy", "cossin"} f32[B, 2] -> f32[B, 4, 4] SE(3) with R = R_z(yaw), t = (x, y, 0)."""
  x, y = pose["xy"][:, 0], pose["xy"][:, 1]
  c, s = pose["cossin"][:, 0], pose["cossin"][:, 1]
  zero = jnp.zeros_like(c)
  one = jnp.ones_like(c)
  rows = [jnp.stack([c, -s, zero, x], -1), jnp.stack([s, c, zero, y], -1),
          jnp.stack([zero, zero, one, zero], -1), jnp.stack([zero, zero, zero, one], -1)]
  return jnp.stack(rows, axis=-2)  # [B, 4, 4]


def pooled_matching(corr: jax.Array, corr_valid: jax.Array | None,
                    temperature: float) -> jax.Array:
  """f32[B, 2 K] of corr f32[B, X, Y, K]: over the cells whose every shift is valid, the mean of
  the per-cell softmax(corr / T) (a vote over the shifts) and the softmax of the mean corr / T.

  Every ground cell moves by nearly the same shift, so the match lives in these sums over the
  map, while a cell alone is noisy (experiments.matchability --model); both are linear in what
  a translation read-out needs, so the MLP does not have to learn an argmax per cell.
  """
  corr = corr.astype(jnp.float32)
  if corr_valid is None:
    weight = jnp.ones(corr.shape[:3], jnp.float32)
  else:
    weight = jnp.all(corr_valid > 0, axis=-1).astype(jnp.float32)  # [B, X, Y]
  total = jnp.sum(weight, axis=(1, 2))[:, None] + 1e-6  # [B, 1]
  votes = jnp.einsum("bxy,bxyk->bk", weight, jax.nn.softmax(corr / temperature, -1)) / total
  mean_corr = jnp.einsum("bxy,bxyk->bk", weight, corr) / total
  return jnp.concatenate([votes, jax.nn.softmax(mean_corr / temperature, -1)], axis=-1)


class PoseDecoder(nn.Module):
  """`__call__(corr f32[B, X, Y, K], train=) -> {"xy": f32[B, 2], "cossin": f32[B, 2]}`."""

  conv_channels: Sequence[int] = (64, 32, 8)
  conv_strides: Sequence[int] = (2, 1, 1)
  use_batchnorm: bool = True
  input_batchnorm: bool = True
  mlp_width: int = 512
  head_width: int = 64
  max_dist_m: float = 4.0
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None
  norm: str = "batch"
  identity_rotation_init: bool = False
  rotation_kernel_scale: float = 1e-4
  input_softmax_temperature: float = 0.0
  pooled_temperature: float = 0.0
  lowering: str = "xla"  # `model.lowering` (`bevodom_jax.lowering`)

  @nn.compact
  def __call__(self, corr: jax.Array, corr_valid: jax.Array | None = None, *,
               train: bool) -> dict:
    if len(self.conv_channels) != len(self.conv_strides):
      raise ValueError(f"model.decoder: conv_channels {tuple(self.conv_channels)} and "
                       f"conv_strides {tuple(self.conv_strides)} must have the same length")
    if corr.ndim != 4:
      raise ValueError(f"PoseDecoder: expected corr f32[B, X, Y, K], got shape {corr.shape}")
    pooled = None
    if self.pooled_temperature > 0:
      pooled = pooled_matching(corr, corr_valid, self.pooled_temperature)
    if self.input_softmax_temperature > 0:
      corr = jax.nn.softmax(corr.astype(jnp.float32) / self.input_softmax_temperature, axis=-1)
    x = corr.astype(self.dtype)
    if self.input_batchnorm:
      # Correlation values are sums of products of sum-pooled BEV cells; their scale varies by
      # orders of magnitude with the scene (docs/reference.md §4 scale note).
      x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5,
                       dtype=self.dtype, axis_name=self.bn_axis_name, name="input_bn")(x)
    for index, (features, stride) in enumerate(zip(self.conv_channels, self.conv_strides)):
      conv = functools.partial(nn.Conv, features, (3, 3), strides=(stride, stride),
                               use_bias=not self.use_batchnorm, dtype=self.dtype,
                               name=f"conv{index}")
      if (stride == 1 and min(x.shape[1:3]) >= 3
          and lowering_lib.resolve(self.lowering) == "explicit"):  # replicate padding, in-conv
        x = conv(padding=((1, 1), (1, 1)),
                 conv_general_dilated=lowering_lib.conv_replicate_padded)(x)
      else:
        x = conv(padding="VALID")(lowering_lib.edge_pad_1(x, self.lowering))  # replicate pad
      if self.use_batchnorm:
        x = norm_layer(self.norm, train, dtype=self.dtype, axis_name=self.bn_axis_name,
                       name=f"bn{index}", lowering=self.lowering)(x)
        x = nn.leaky_relu(x, 0.01)
      else:
        x = nn.relu(x)
    x = x.reshape(x.shape[0], -1)  # [B, X' Y' C']
    if pooled is not None:
      x = jnp.concatenate([x, pooled.astype(self.dtype)], axis=-1)
    x = nn.leaky_relu(nn.Dense(self.mlp_width, dtype=self.dtype, name="fc1")(x), 0.01)
    heads = {}
    for head in ("trans", "rot"):
      h = nn.leaky_relu(nn.Dense(self.head_width, dtype=self.dtype, name=f"{head}_fc1")(x), 0.01)
      init = {}
      if head == "rot" and self.identity_rotation_init:
        init = dict(kernel_init=nn.initializers.variance_scaling(self.rotation_kernel_scale,
                                                                 "fan_in", "normal"),
                    bias_init=lambda key, shape, dtype: jnp.array([1.0, 0.0], dtype))
      heads[head] = nn.Dense(2, dtype=self.dtype, name=f"{head}_fc2", **init)(h)
    return postprocess_heads(heads["trans"], heads["rot"], self.max_dist_m)


class FlowHead(nn.Module):
  """BEV-ODOM2's flow regression, small: `__call__(corr f32[B, X, Y, K], *, train) -> f32[B, X,
  Y, 2]`, every crop cell's shift (dx, dy) in cells, in `train.losses.flow_targets`' convention.

  Convs 3x3 (zero padding) of `channels`, each + norm + LeakyReLU(0.01), then a 1x1 conv to 2.
  BEV-ODOM2 regresses it with a U-Net whose last feature also feeds the pose head
  (docs/reference.md §5.3a); here it is a side branch on the same correlation: it shapes the BEV
  features through the correlation, and the pose does not read it (an inference that returns
  only the pose compiles it away).
  """

  channels: Sequence[int] = (32, 32)
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None
  norm: str = "batch"

  @nn.compact
  def __call__(self, corr: jax.Array, *, train: bool) -> jax.Array:
    if corr.ndim != 4:
      raise ValueError(f"FlowHead: expected corr f32[B, X, Y, K], got shape {corr.shape}")
    x = corr.astype(self.dtype)
    for index, features in enumerate(self.channels):
      x = nn.Conv(features, (3, 3), padding="SAME", use_bias=False, dtype=self.dtype,
                  name=f"conv{index}")(x)
      x = norm_layer(self.norm, train, dtype=self.dtype, axis_name=self.bn_axis_name,
                     name=f"norm{index}")(x)
      x = nn.leaky_relu(x, 0.01)
    flow = nn.Conv(2, (1, 1), dtype=self.dtype, name="out")(x)
    return flow.astype(jnp.float32)
