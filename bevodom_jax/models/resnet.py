"""ResNet-18/34/50 trunks (Flax Linen) returning the four stage outputs C2..C5.

torchvision/mmdet layout (docs/reference.md §2.1): 7x7/2 stem conv + BN + ReLU + 3x3/2 max pool,
then 4 stages at
strides 4, 8, 16, 32. ResNet-18/34 use `BasicBlock`; ResNet-50 uses the pytorch-style `Bottleneck`
(stride on the 3x3 conv). Padding is torch-style symmetric `k // 2` on each side, which gives
h = ceil(H / stride) at every stage (the same sizes as 'SAME') and keeps the shortcut (1x1/2) and
the main branch (3x3/2) sampling the same input pixels (flax 'SAME' pads (0, 1) on even sizes and
shifts the 3x3 by one pixel against the 1x1). Convs: He-normal fan-out init (torchvision), no bias;
BN: eps 1e-5, flax momentum 0.9 (= 1 - torch momentum 0.1, docs/reference.md §8.15); params
float32, compute in
`dtype`.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevodom_jax import lowering as lowering_lib

# torchvision `kaiming_normal_(mode="fan_out", nonlinearity="relu")`.
he_normal_fan_out = nn.initializers.variance_scaling(2.0, "fan_out", "normal")

BN_MOMENTUM = 0.9  # flax momentum = 1 - torch momentum (0.1)
BN_EPS = 1e-5

STAGE_BLOCKS = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
}


def conv(features: int, kernel: int, stride: int = 1, *, dilation: int = 1, use_bias: bool = False,
         dtype: Any = jnp.float32, name: str | None = None,
         kernel_init=he_normal_fan_out, lowering: str = "xla") -> nn.Conv:
  """Torch-style conv: symmetric padding `dilation * (kernel // 2)`; `lowering` as
  `model.lowering` (`bevodom_jax.lowering`)."""
  pad = dilation * (kernel // 2)
  return nn.Conv(features, (kernel, kernel), strides=(stride, stride),
                 padding=((pad, pad), (pad, pad)), kernel_dilation=(dilation, dilation),
                 use_bias=use_bias, dtype=dtype, kernel_init=kernel_init, name=name,
                 conv_general_dilated=lowering_lib.conv_general_dilated(lowering))


def batch_norm(train: bool, *, dtype: Any, name: str | None = None, momentum: float = BN_MOMENTUM,
               epsilon: float = BN_EPS, axis_name: str | None = None) -> nn.BatchNorm:
  """BatchNorm; `axis_name` (e.g. "data" under shard_map) reduces the statistics over devices."""
  return nn.BatchNorm(use_running_average=not train, momentum=momentum, epsilon=epsilon,
                      dtype=dtype, axis_name=axis_name, name=name)


NORMS = ("batch", "group")
GROUP_NORM_GROUPS = 8


class GroupNorm(nn.Module):
  """`nn.GroupNorm` (the same parameters "scale" and "bias" [C]) computed by
  `lowering.group_norm`, the form for `model.lowering="explicit"`."""

  num_groups: int
  epsilon: float = BN_EPS
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    channels = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (channels,), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros, (channels,), jnp.float32)
    return lowering_lib.group_norm(x, scale, bias, self.num_groups,
                                   self.epsilon).astype(self.dtype)


def norm_layer(kind: str, train: bool, *, dtype: Any, name: str,
               axis_name: str | None = None, lowering: str = "xla"):
  """"batch": `batch_norm`; "group": GroupNorm over 8 groups (fewer when the channels are not a
  multiple of 8), per example, so it needs no batch statistics and trains the same at any batch
  (flax's, or `GroupNorm` above when `lowering` resolves to "explicit").
  Returns a callable `f32[..., C] -> f32[..., C]`."""
  if kind == "batch":
    return batch_norm(train, dtype=dtype, axis_name=axis_name, name=name)
  if kind != "group":
    raise ValueError(f"model.norm: expected one of {NORMS}, got {kind!r}")

  def apply(x):
    groups = math.gcd(GROUP_NORM_GROUPS, x.shape[-1])
    if lowering_lib.resolve(lowering) == "explicit":
      return GroupNorm(num_groups=groups, epsilon=BN_EPS, dtype=dtype, name=name)(x)
    return nn.GroupNorm(num_groups=groups, epsilon=BN_EPS, dtype=dtype, name=name)(x)

  return apply


class BasicBlock(nn.Module):
  """conv3x3(stride) N ReLU conv3x3 N (+ shortcut) ReLU; `f32[B, h, w, C] -> [B, h/s, w/s, F]`;
  N = BatchNorm (`norm="batch"`, torchvision) or GroupNorm (`norm="group"`)."""

  features: int
  stride: int = 1
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None
  norm: str = "batch"
  lowering: str = "xla"

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
    bn = functools.partial(norm_layer, self.norm, train, dtype=self.dtype,
                           axis_name=self.bn_axis_name, lowering=self.lowering)
    cv = functools.partial(conv, dtype=self.dtype, lowering=self.lowering)
    y = cv(self.features, 3, self.stride, name="conv1")(x)
    y = nn.relu(bn(name="bn1")(y))
    y = cv(self.features, 3, name="conv2")(y)
    y = bn(name="bn2")(y)
    if self.stride != 1 or x.shape[-1] != self.features:
      x = cv(self.features, 1, self.stride, name="downsample_conv")(x)
      x = bn(name="downsample_bn")(x)
    return nn.relu(y + x)


class Bottleneck(nn.Module):
  """Pytorch-style bottleneck (stride on the 3x3); output channels = 4 * planes."""

  planes: int
  stride: int = 1
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
    bn = functools.partial(batch_norm, train, dtype=self.dtype, axis_name=self.bn_axis_name)
    out_features = 4 * self.planes
    y = conv(self.planes, 1, dtype=self.dtype, name="conv1")(x)
    y = nn.relu(bn(name="bn1")(y))
    y = conv(self.planes, 3, self.stride, dtype=self.dtype, name="conv2")(y)
    y = nn.relu(bn(name="bn2")(y))
    y = conv(out_features, 1, dtype=self.dtype, name="conv3")(y)
    y = bn(name="bn3")(y)
    if self.stride != 1 or x.shape[-1] != out_features:
      x = conv(out_features, 1, self.stride, dtype=self.dtype, name="downsample_conv")(x)
      x = bn(name="downsample_bn")(x)
    return nn.relu(y + x)


class ResNet(nn.Module):
  """ResNet trunk; `__call__(f32[B, H, W, 3]) -> (C2, C3, C4, C5)`.

  C_k: `[B, ceil(H / 2^k), ceil(W / 2^k), c_k]` with c = base_width * (1, 2, 4, 8) for BasicBlock
  nets and 4x that for ResNet-50 (base_width 64: 256, 512, 1024, 2048).
  """

  depth: str = "resnet50"  # resnet18 | resnet34 | resnet50
  base_width: int = 64
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, images: jax.Array, *, train: bool) -> tuple[jax.Array, ...]:
    if self.depth not in STAGE_BLOCKS:
      raise ValueError(f"model.encoder.backbone: expected one of {sorted(STAGE_BLOCKS)}, "
                       f"got {self.depth!r}")
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"ResNet: expected images f32[B, H, W, 3], got shape {images.shape}")
    kind, blocks_per_stage = STAGE_BLOCKS[self.depth]
    bn = functools.partial(batch_norm, train, dtype=self.dtype, axis_name=self.bn_axis_name)
    x = conv(self.base_width, 7, 2, dtype=self.dtype, name="stem_conv")(images)
    x = nn.relu(bn(name="stem_bn")(x))
    # torch MaxPool2d(3, 2, padding=1): pads with -inf, so it is 'SAME'-sized and symmetric.
    x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
    outputs = []
    for stage, num_blocks in enumerate(blocks_per_stage):
      width = self.base_width * 2**stage
      for block in range(num_blocks):
        stride = 2 if (stage > 0 and block == 0) else 1
        name = f"layer{stage + 1}_{block}"
        if kind == "basic":
          x = BasicBlock(width, stride, dtype=self.dtype, bn_axis_name=self.bn_axis_name,
                         name=name)(x, train=train)
        else:
          x = Bottleneck(width, stride, dtype=self.dtype, bn_axis_name=self.bn_axis_name,
                         name=name)(x, train=train)
      outputs.append(x)
    return tuple(outputs)


def stage_channels(depth: str, base_width: int) -> Sequence[int]:
  """Channels of C2..C5 for `depth` at `base_width`."""
  kind, _ = STAGE_BLOCKS[depth]
  mult = 4 if kind == "bottleneck" else 1
  return tuple(mult * base_width * 2**s for s in range(4))
