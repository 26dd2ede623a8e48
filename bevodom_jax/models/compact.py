"""Compact image encoder for CPU presets (`model.encoder.backbone="compact"`; not in the paper).

    images [B, H, W, 3] -> stem (w) N ReLU                                   stride 4
      -> BasicBlock(w) -> BasicBlock(2w, /2) -> BasicBlock(2w)               stride 8
      -> 1x1 conv -> D depth logits and C context channels                   [B, H/8, W/8, D + C]
         (x `lift_rows` = k sub-rows per row, depth to space: [B, k H/8, W/8, D + C];
          the context then adds a linear embedding of each (8 / k) x 8 pixel patch or, with
          `fine_highpass_sigma`, of the patch's mean of the image minus its Gaussian blur)

Trunk `"efficientnet_lite0"` (`model.encoder.compact_trunk`): the stem and the three blocks are
replaced by EfficientNet-Lite0 up to stride 8 (40 channels; `models/efficientnet_lite.py`), the
trunk that ImageNet weights can initialise (`model.encoder.pretrained`, docs/pretrained.md).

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
import numpy as np

from bevodom_jax import lowering as lowering_lib
from bevodom_jax.models import efficientnet_lite
from bevodom_jax.models.resnet import BasicBlock, conv, norm_layer

OUTPUT_STRIDE = 8
STEMS = ("patch4", "conv5")
TRUNKS = ("basic", efficientnet_lite.NAME)


def _blur_matrix(n: int, sigma: float) -> np.ndarray:
  """f64[n, n]: 1-D Gaussian blur (radius round(3 sigma), edges replicated) as a matrix."""
  radius = max(1, int(round(3 * sigma)))
  offsets = np.arange(-radius, radius + 1)
  taps = np.exp(-0.5 * (offsets / sigma) ** 2)
  taps /= taps.sum()
  m = np.zeros((n, n), np.float64)
  for i in range(n):
    np.add.at(m[i], np.clip(i + offsets, 0, n - 1), taps)
  return m


def _cell_mean_matrix(n: int, cell: int) -> np.ndarray:
  """f64[ceil(n / cell), n]: row i averages pixels [cell i, cell i + cell); pixels past the end
  count as zeros (the zero padding of `patchify`)."""
  m = np.zeros((-(-n // cell), n), np.float64)
  for i in range(m.shape[0]):
    m[i, cell * i: min(n, cell * i + cell)] = 1.0 / cell
  return m


def highpass(images: jax.Array, sigma: float) -> jax.Array:
  """`images [B, H, W, C]` minus their Gaussian blur (sigma in pixels, per channel, edges
  replicated): a fixed difference-of-Gaussians that keeps texture and drops the slowly varying
  colour of the scene. The separable blur is two GEMMs with constant band matrices (a
  depthwise conv cost 0.4 s per train step on XLA CPU, measured)."""
  _, height, width, _ = images.shape
  rows = jnp.asarray(_blur_matrix(height, sigma), images.dtype)
  cols = jnp.asarray(_blur_matrix(width, sigma), images.dtype)
  blurred = jnp.einsum("ih,bhwc->biwc", rows, images)
  blurred = jnp.einsum("jw,biwc->bijc", cols, blurred)
  return images - blurred


def highpass_cell_means(images: jax.Array, sigma: float, cell: tuple[int, int],
                        lowering: str = "xla") -> jax.Array:
  """Mean over each p x q cell (zero padded at the bottom / right) of `highpass(images)`:
  `[B, H, W, C] -> [B, ceil(H / p), ceil(W / q), C]`.

  `lowering` "explicit" (`bevodom_jax.lowering`): the map is linear in the image, M_r X M_c^T -
  (M_r R) X (M_c C)^T with the cell means M and the blurs R, C folded into constant matrices,
  applied as two GEMMs, the columns first (W shrinks by q): no full-size blurred image.
  """
  ph, pw = cell
  batch, height, width, chans = images.shape
  out_h, out_w = -(-height // ph), -(-width // pw)
  if lowering_lib.resolve(lowering) != "explicit":
    return patchify(highpass(images, sigma), cell).reshape(batch, out_h, out_w, ph * pw,
                                                           chans).mean(-2)
  mean_r, mean_c = _cell_mean_matrix(height, ph), _cell_mean_matrix(width, pw)
  cols = np.concatenate([mean_c, mean_c @ _blur_matrix(width, sigma)], 0)  # [2 w', W]
  rows = np.stack([mean_r, mean_r @ _blur_matrix(height, sigma)], 0)  # [2, h', H]
  x = jnp.moveaxis(images, -1, 1).reshape(-1, width)  # [B C H, W]
  x = jnp.dot(x, jnp.asarray(cols.T, images.dtype)).reshape(batch, chans, height, 2, out_w)
  x = jnp.einsum("tih,bchtj->btcij", jnp.asarray(rows, images.dtype), x)  # [B, 2, C, h', w']
  return jnp.moveaxis(x[:, 0] - x[:, 1], 1, -1)  # [B, h', w', C]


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
  fine_highpass_sigma: float = 0.0  # > 0: the fine embedding reads cell means of `highpass`
  zero_init_head: bool = False  # the 1x1 head starts at 0: depth = the prior, context = fine
  trunk: str = "basic"  # TRUNKS: the stem + BasicBlocks, or EfficientNet-Lite0 to stride 8
  freeze_bn: bool = False  # the Lite trunk's BN keeps its (ImageNet) statistics in training
  lowering: str = "xla"  # `model.lowering` (`bevodom_jax.lowering`)
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  def _basic_trunk(self, images: jax.Array, train: bool) -> jax.Array:
    block = dict(dtype=self.dtype, bn_axis_name=self.bn_axis_name, norm=self.norm,
                 lowering=self.lowering)
    stem_norm = norm_layer(self.norm, train, dtype=self.dtype, axis_name=self.bn_axis_name,
                           name="stem_norm", lowering=self.lowering)
    if self.stem == "patch4":
      x = nn.Dense(self.width, dtype=self.dtype, name="stem_patch")(patchify(images, 4))
      x = nn.relu(stem_norm(x))
    else:
      x = conv(self.width, 5, 2, dtype=self.dtype, lowering=self.lowering,
               name="stem_conv")(images)
      x = nn.max_pool(nn.relu(stem_norm(x)), (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
    x = BasicBlock(self.width, **block, name="block1")(x, train=train)
    x = BasicBlock(2 * self.width, 2, **block, name="block2")(x, train=train)
    x = BasicBlock(2 * self.width, **block, name="block3")(x, train=train)
    return x

  @nn.compact
  def __call__(self, images: jax.Array, *, train: bool) -> tuple[jax.Array, jax.Array]:
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"CompactEncoder: expected images f32[B, H, W, 3], got {images.shape}")
    if self.trunk not in TRUNKS:
      raise ValueError(f"model.encoder.compact_trunk: expected one of {TRUNKS}, got {self.trunk!r}")
    if self.stem not in STEMS:
      raise ValueError(f"model.encoder.stem: expected one of {STEMS}, got {self.stem!r}")
    if self.trunk == efficientnet_lite.NAME:
      x = efficientnet_lite.EfficientNetLiteTrunk(self.lowering, self.dtype, self.bn_axis_name,
                                                  name="trunk")(images,
                                                                train=train and not self.freeze_bn)
    else:
      x = self._basic_trunk(images, train)
    channels = self.depth_bins + self.context_channels
    head_init = nn.initializers.zeros if self.zero_init_head else nn.initializers.lecun_normal()
    out = nn.Conv(self.lift_rows * channels, (1, 1), dtype=self.dtype, kernel_init=head_init,
                  conv_general_dilated=lowering_lib.conv_general_dilated(self.lowering),
                  name="head")(x)
    if self.lift_rows > 1:  # [B, h, w, k C'] -> [B, h k, w, C']: sub-row s of row i is row k i + s
      batch, h, w, _ = out.shape
      out = out.reshape(batch, h, w, self.lift_rows, channels).transpose(0, 1, 3, 2, 4)
      out = out.reshape(batch, h * self.lift_rows, w, channels)
    depth_logits, context = out[..., :self.depth_bins], out[..., self.depth_bins:]
    if self.lift_rows > 1:
      # Texture at the lifted rows' own resolution: a linear embedding of each (8 / k) x 8 pixel
      # patch added to the context (the stride-8 blocks alone carry little of where in their
      # 8 rows the texture lies; DESIGN.md "Learning on CPU").
      cell = (OUTPUT_STRIDE // self.lift_rows, OUTPUT_STRIDE)
      if self.fine_highpass_sigma > 0:
        # A fixed band-pass: the mean over each lifted cell of the image minus its blur. At
        # cell scale the texture of the road is the same in both frames wherever it lands
        # (pixel-level detail is not: it shifts within the cell), so the BEV maps correlate at
        # the true shift from step 0 (DESIGN.md "Learning on CPU", fourth round).
        fine = highpass_cell_means(jax.lax.stop_gradient(images), self.fine_highpass_sigma,
                                   cell, self.lowering)
      else:
        fine = patchify(images, cell)
      context = context + nn.Dense(self.context_channels, dtype=self.dtype, name="fine_patch")(fine)
    return depth_logits, context
