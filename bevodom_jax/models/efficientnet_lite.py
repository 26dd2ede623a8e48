"""EfficientNet-Lite0 up to stride 8, as an ImageNet-initialisable trunk of the compact encoder
(`model.encoder.compact_trunk="efficientnet_lite0"`; not in the paper, docs/pretrained.md).

    images [B, H, W, 3] (ImageNet-normalised) -> to the Lite input range [-1, 1]
      -> 3x3/2 conv (32) BN ReLU6                                              stride 2
      -> MBConv k3 e1 (16) -> MBConv k3 e6 /2 (24) x 2 -> MBConv k5 e6 /2 (40) x 2  stride 8
                                                                     [B, H/8, W/8, 40]

MBConv (EfficientNet-Lite: no squeeze-excitation, ReLU6): 1x1 expand (x e) BN ReLU6, k x k
depthwise (stride s) BN ReLU6, 1x1 project BN, + input when s = 1 and the channels agree.
Padding is TensorFlow's "SAME" (the official checkpoints are TF ones): ceil(n / s) outputs, the
odd pixel of padding at the bottom / right. BN eps 1e-3 (TF). The rest of EfficientNet-Lite0
(stages 4-7 at strides 16 / 32, the 1280-channel head, the classifier) is not built: the lift
reads stride 8. Layout and key names of the weights: `bevodom_jax.pretrained` (EfficientNet-Lite
branch); the Lite checkpoints expect RGB scaled as (x - 127) / 128, so the trunk first maps the
pipeline's ImageNet normalisation onto that range (a fixed affine map per channel).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevodom_jax import lowering as lowering_lib
from bevodom_jax.data.input_pipeline import IMAGENET_MEAN, IMAGENET_STD

NAME = "efficientnet_lite0"
STEM_CHANNELS = 32
# (kernel, stride, expand ratio, output channels) of each MBConv block up to stride 8 (the first
# three stages of EfficientNet-Lite0: r1_k3_s1_e1_o16, r2_k3_s2_e6_o24, r2_k5_s2_e6_o40).
BLOCKS = ((3, 1, 1, 16), (3, 2, 6, 24), (3, 1, 6, 24), (5, 2, 6, 40), (5, 1, 6, 40))
OUTPUT_CHANNELS = BLOCKS[-1][3]
BN_EPS = 1e-3  # TensorFlow's EfficientNet
BN_MOMENTUM = 0.99


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
  """TensorFlow "SAME" padding of one axis: (before, after), the larger half after."""
  out = -(-size // stride)
  total = max((out - 1) * stride + kernel - size, 0)
  return total // 2, total - total // 2


def depthwise_conv(x: jax.Array, kernel: jax.Array, stride: int, lowering: str = "xla") -> jax.Array:
  """`x [B, H, W, C]`, `kernel [k, k, 1, C]` -> [B, ceil(H / s), ceil(W / s), C], SAME padding.

  `lowering` "explicit" (`bevodom_jax.lowering`): the k^2 taps as strided slices of the padded
  map, multiplied and summed (elementwise work XLA fuses; grouped convs are a slow path of XLA
  CPU); "xla": `lax.conv_general_dilated` with one group per channel. Same values.
  """
  k = kernel.shape[0]
  _, height, width, chans = x.shape
  pads = (same_padding(height, k, stride), same_padding(width, k, stride))
  if lowering_lib.resolve(lowering) != "explicit":
    return jax.lax.conv_general_dilated(x, kernel, (stride, stride), pads,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        feature_group_count=chans)
  xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
  out_h, out_w = -(-height // stride), -(-width // stride)
  out = None
  for i in range(k):
    for j in range(k):
      tap = jax.lax.slice(xp, (0, i, j, 0),
                          (xp.shape[0], i + stride * (out_h - 1) + 1,
                           j + stride * (out_w - 1) + 1, chans), (1, stride, stride, 1))
      term = tap * kernel[i, j, 0]
      out = term if out is None else out + term
  return out


class _DepthwiseConv(nn.Module):
  kernel_size: int
  stride: int
  lowering: str = "xla"
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel = self.param("kernel", nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
                        (self.kernel_size, self.kernel_size, 1, x.shape[-1]), jnp.float32)
    return depthwise_conv(x, kernel.astype(self.dtype), self.stride, self.lowering)


class EfficientNetLiteTrunk(nn.Module):
  """`__call__(images f32[B, H, W, 3], train=) -> f32[B, ceil(H / 8), ceil(W / 8), 40]`.

  `train` switches BatchNorm to batch statistics; the compact encoder passes `train and not
  model.encoder.freeze_bn` (the ImageNet runs of docs/pretrained.md freeze it: mmdet's
  `norm_eval`). A random start draws every kernel He-normal over flax's fan-out of its shape
  (k^2 C for the depthwise kernels, not TF's k^2); each conv is followed by BatchNorm.
  """

  lowering: str = "xla"
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  def _bn(self, train: bool, name: str):
    return nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM, epsilon=BN_EPS,
                        dtype=self.dtype, axis_name=self.bn_axis_name, name=name)

  def _conv1x1(self, features: int, name: str):
    return nn.Conv(features, (1, 1), use_bias=False, dtype=self.dtype, name=name,
                   kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
                   conv_general_dilated=lowering_lib.conv_general_dilated(self.lowering))

  @nn.compact
  def __call__(self, images: jax.Array, *, train: bool) -> jax.Array:
    # ImageNet normalisation -> RGB in [0, 255] -> (x - 127) / 128, the Lite checkpoints' input.
    scale = jnp.asarray(IMAGENET_STD * 255.0 / 128.0, images.dtype)
    shift = jnp.asarray((IMAGENET_MEAN * 255.0 - 127.0) / 128.0, images.dtype)
    x = images * scale + shift
    _, height, width, _ = x.shape
    pads = (same_padding(height, 3, 2), same_padding(width, 3, 2))
    x = nn.Conv(STEM_CHANNELS, (3, 3), strides=(2, 2), padding=pads, use_bias=False,
                dtype=self.dtype, name="stem_conv")(x)
    x = jnp.clip(self._bn(train, "stem_bn")(x), 0.0, 6.0)
    for b, (k, s, e, out) in enumerate(BLOCKS):
      inputs = x
      if e != 1:
        x = self._conv1x1(inputs.shape[-1] * e, f"block{b}_expand_conv")(x)
        x = jnp.clip(self._bn(train, f"block{b}_expand_bn")(x), 0.0, 6.0)
      x = _DepthwiseConv(k, s, self.lowering, self.dtype, name=f"block{b}_depthwise_conv")(x)
      x = jnp.clip(self._bn(train, f"block{b}_depthwise_bn")(x), 0.0, 6.0)
      x = self._bn(train, f"block{b}_project_bn")(self._conv1x1(out, f"block{b}_project_conv")(x))
      if s == 1 and inputs.shape[-1] == out:
        x = x + inputs
    return x
