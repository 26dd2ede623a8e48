"""Compact image encoder for CPU presets (`model.encoder.backbone="compact"`; not in the paper).

    images [B, H, W, 3] -> stem (w) N ReLU                                   stride 4
      -> BasicBlock(w) -> BasicBlock(2w, /2) -> BasicBlock(2w)               stride 8
      -> 1x1 conv -> D depth logits and C context channels                   [B, H/8, W/8, D + C]
         (x `lift_rows` = k sub-rows per row, depth to space: [B, k H/8, W/8, D + C];
          the context then adds a linear embedding of each (8 / k) x 8 pixel patch)

Stem: "patch4" (default) embeds each 4 x 4 pixel patch with one dense layer (the ConvNeXt stem;
on XLA CPU a GEMM, ~50x faster than the conv stem's forward + backward at 96 x 320, measured),
"conv5" is a 5x5/2 conv + 3x3/2 max pool (the ResNet-like stem). N is `norm` ("group" in the CPU
presets: per-example statistics). It replaces ResNet + SECOND-FPN +
DepthNet (camera SE, ASPP, DCN) of the paper: on a 2-core CPU trained from scratch, that stack
costs most of the step and did not learn the speed (DESIGN.md, "Learning on CPU"). The output is
the pair (depth logits, context) that DepthNet gives, so lift-splat and everything after it are
the paper's.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevodom_jax.models.resnet import BasicBlock, conv, norm_layer

OUTPUT_STRIDE = 8
STEMS = ("patch4", "conv5")


def patchify(images: jax.Array, patch: int | tuple[int, int]) -> jax.Array:
  """`[B, H, W, C] -> [B, ceil(H / p), ceil(W / q), p q C]` for p x q patches (an int: square;
  zero padding at the bottom/right); channel (i q + j) C + c of output cell (y, x) is pixel
  (p y + i, q x + j), channel c."""
  ph, pw = (patch, patch) if isinstance(patch, int) else patch
  batch, height, width, channels = images.shape
  x = jnp.pad(images, ((0, 0), (0, -height % ph), (0, -width % pw), (0, 0)))
  h, w = x.shape[1] // ph, x.shape[2] // pw
  x = x.reshape(batch, h, ph, w, pw, channels).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(batch, h, w, ph * pw * channels)


class CompactEncoder(nn.Module):
  """`__call__(images f32[B, H, W, 3], train=) -> (depth_logits [B, h, w, D], context [B, h, w, C])`
  with h, w = lift_rows ceil(H / 8), ceil(W / 8)."""

  width: int
  depth_bins: int
  context_channels: int
  norm: str = "group"
  stem: str = "patch4"
  lift_rows: int = 1  # sub-rows per output row (depth to space): rows at stride 8 / lift_rows
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, images: jax.Array, *, train: bool) -> tuple[jax.Array, jax.Array]:
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"CompactEncoder: expected images f32[B, H, W, 3], got {images.shape}")
    if self.stem not in STEMS:
      raise ValueError(f"model.encoder.stem: expected one of {STEMS}, got {self.stem!r}")
    block = dict(dtype=self.dtype, bn_axis_name=self.bn_axis_name, norm=self.norm)
    stem_norm = norm_layer(self.norm, train, dtype=self.dtype, axis_name=self.bn_axis_name,
                           name="stem_norm")
    if self.stem == "patch4":
      x = nn.Dense(self.width, dtype=self.dtype, name="stem_patch")(patchify(images, 4))
      x = nn.relu(stem_norm(x))
    else:
      x = conv(self.width, 5, 2, dtype=self.dtype, name="stem_conv")(images)
      x = nn.max_pool(nn.relu(stem_norm(x)), (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
    x = BasicBlock(self.width, **block, name="block1")(x, train=train)
    x = BasicBlock(2 * self.width, 2, **block, name="block2")(x, train=train)
    x = BasicBlock(2 * self.width, **block, name="block3")(x, train=train)
    channels = self.depth_bins + self.context_channels
    out = nn.Conv(self.lift_rows * channels, (1, 1), dtype=self.dtype, name="head")(x)
    if self.lift_rows > 1:  # [B, h, w, k C'] -> [B, h k, w, C']: sub-row s of row i is row k i + s
      batch, h, w, _ = out.shape
      out = out.reshape(batch, h, w, self.lift_rows, channels).transpose(0, 1, 3, 2, 4)
      out = out.reshape(batch, h * self.lift_rows, w, channels)
    depth_logits, context = out[..., :self.depth_bins], out[..., self.depth_bins:]
    if self.lift_rows > 1:
      # Texture at the lifted rows' own resolution: a linear embedding of each (8 / k) x 8 pixel
      # patch added to the context (the stride-8 blocks alone carry little of where in their
      # 8 rows the texture lies; DESIGN.md "Learning on CPU").
      fine = patchify(images, (OUTPUT_STRIDE // self.lift_rows, OUTPUT_STRIDE))
      context = context + nn.Dense(self.context_channels, dtype=self.dtype, name="fine_patch")(fine)
    return depth_logits, context
