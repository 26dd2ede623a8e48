"""SECOND-FPN neck (mmdet3d `SECONDFPN`, docs/reference.md §2.1): C2..C5 -> one map at the output
stride.

Per level, a bias-free conv (downsampling, kernel = stride) or conv-transpose (upsampling,
kernel = stride) brings the level to `output_stride`, then BN(eps 1e-3, flax momentum 0.99 =
1 - torch 0.01) + ReLU; the 4 maps (fpn_channels each) are concatenated -> 4 * fpn_channels.

Sizes: level k has size ceil(H / s_k). Downsampling by a factor f pads the bottom/right with zeros
to a multiple of f (so output cell j covers input cells [f j, f j + f), ceil sizes); upsampled maps
(f * ceil(H / s_k) >= ceil(H / output_stride)) are cropped at the bottom/right. All levels then have
`ceil(H / output_stride) x ceil(W / output_stride)`, the size the frustum assumes.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LEVEL_STRIDES = (4, 8, 16, 32)
SUPPORTED_OUTPUT_STRIDES = (4, 8, 16)


class SecondFPN(nn.Module):
  """`__call__((C2, C3, C4, C5), train=) -> f32[B, ceil(H/s), ceil(W/s), 4 * fpn_channels]`.

  Attributes:
    image_hw: the network input (H, W); fixes the output size ceil(H / output_stride).
  """

  image_hw: tuple[int, int]
  fpn_channels: int = 128
  output_stride: int = 16
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, levels: Sequence[jax.Array], *, train: bool) -> jax.Array:
    if self.output_stride not in SUPPORTED_OUTPUT_STRIDES:
      raise ValueError(f"model.encoder.output_stride: expected one of {SUPPORTED_OUTPUT_STRIDES},"
                       f" got {self.output_stride}")
    if len(levels) != 4:
      raise ValueError(f"SecondFPN: expected 4 levels (C2..C5), got {len(levels)}")
    out_h = math.ceil(self.image_hw[0] / self.output_stride)
    out_w = math.ceil(self.image_hw[1] / self.output_stride)
    outputs = []
    for index, (x, level_stride) in enumerate(zip(levels, LEVEL_STRIDES)):
      expected = (math.ceil(self.image_hw[0] / level_stride),
                  math.ceil(self.image_hw[1] / level_stride))
      if tuple(x.shape[1:3]) != expected:
        raise ValueError(f"SecondFPN: level C{index + 2} has spatial size {x.shape[1:3]}, "
                         f"expected {expected} for image_hw {self.image_hw}")
      name = f"deblock{index}"
      if level_stride <= self.output_stride:
        factor = self.output_stride // level_stride
        pad_h = -x.shape[1] % factor
        pad_w = -x.shape[2] % factor
        x = jnp.pad(x, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))
        y = nn.Conv(self.fpn_channels, (factor, factor), strides=(factor, factor),
                    padding="VALID", use_bias=False, dtype=self.dtype, name=f"{name}_conv")(x)
      else:
        factor = level_stride // self.output_stride
        y = nn.ConvTranspose(self.fpn_channels, (factor, factor), strides=(factor, factor),
                             padding="VALID", use_bias=False, dtype=self.dtype,
                             name=f"{name}_deconv")(x)
        y = y[:, :out_h, :out_w]
      y = nn.BatchNorm(use_running_average=not train, momentum=0.99, epsilon=1e-3,
                       dtype=self.dtype, axis_name=self.bn_axis_name, name=f"{name}_bn")(y)
      outputs.append(nn.relu(y))
    return jnp.concatenate(outputs, axis=-1)  # [B, h, w, 4 * fpn_channels]
