"""BEVDepth DepthNet (docs/reference.md §2.2): depth logits and context features from the FPN map.

    x -> reduce conv 3x3 (+bias) + BN + ReLU                         [B, h, w, M]
      -> context: camera SE -> 1x1 conv (+bias) -> context_channels   [B, h, w, C]
      -> depth:   camera SE -> num_depth_blocks x BasicBlock -> [ASPP] -> DCN 3x3 (groups)
                  -> 1x1 conv (+bias) -> D logits                     [B, h, w, D]

Camera SE (paper eq. 1): gate = sigmoid(W2 relu(W1 MLP(cam))), out = x * gate, one MLP + SE per
branch. Deviation (docs/reference.md §2.2 gotcha): the authors feed [fx, fy, cx, cy, ida, bda,
sensor2ego] through
BatchNorm1d, which zeroes it when every sample has the same camera, so their SE is a learned
constant gate. Here the camera vector is fixed and hand-normalised (`camera_vector`), no BN over
the batch, so the gate really depends on the camera.

DCN: `dcn="deformable"` is deformable conv v1 (mmcv `DCN`, 1 offset group, offsets from a
zero-initialised 3x3 conv, bilinear sampling with zeros outside, grouped weights, no bias), written
with gathers; `dcn="grouped"` is the grouped 3x3 conv it equals at init (same `kernel` param).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevodom_jax.models.resnet import BasicBlock, batch_norm, conv

# BEVDepth ASPP `_init_weight`: kaiming_normal_ (fan_in, ReLU gain).
he_normal_fan_in = nn.initializers.variance_scaling(2.0, "fan_in", "normal")

CAMERA_VECTOR_SIZE = 16
DCN_KINDS = ("deformable", "grouped")


def camera_vector(K: jax.Array, cam_to_ego: jax.Array, image_hw: tuple[int, int]) -> jax.Array:
  """Hand-normalised camera description for the SE gates.

  Args:
    K: f32[B, 3, 3] intrinsics of the network input.
    cam_to_ego: f32[B, 4, 4].
    image_hw: (H, W) of the network input.
  Returns:
    f32[B, 16]: [fx / W, fy / H, cx / W - 0.5, cy / H - 0.5, cam_to_ego[:3, :4] row-major].
    Resize-invariant (fx and W scale together) and O(1); translations are in metres.
  """
  height, width = image_hw
  K = K.astype(jnp.float32)
  intrinsics = jnp.stack([K[:, 0, 0] / width, K[:, 1, 1] / height,
                          K[:, 0, 2] / width - 0.5, K[:, 1, 2] / height - 0.5], axis=-1)  # [B, 4]
  extrinsics = cam_to_ego[:, :3, :4].astype(jnp.float32).reshape(-1, 12)  # [B, 12]
  return jnp.concatenate([intrinsics, extrinsics], axis=-1)


def deform_conv(x: jax.Array, offsets: jax.Array, kernel: jax.Array, *, groups: int,
                dilation: int = 1) -> jax.Array:
  """Deformable convolution v1, stride 1, padding `dilation * (k // 2)` (mmcv layout).

  Output (i, j), tap (a, b) samples x bilinearly at
  (i + (a - k//2) dilation + dy_ab(i, j), j + (b - k//2) dilation + dx_ab(i, j)), each of the
  4 bilinear corners contributing 0 when it lies outside the map (mmcv `deformable_im2col`).

  Args:
    x: f32[B, h, w, Cin].
    offsets: f32[B, h, w, 2 k k]; channel 2 t = dy, 2 t + 1 = dx of tap t = a k + b (mmcv order).
    kernel: f32[k, k, Cin / groups, Cout] (flax/lax grouped HWIO layout: output channel o uses
      input group o // (Cout / groups)).
    groups: number of channel groups.
  Returns:
    f32[B, h, w, Cout] in the dtype of x.
  """
  batch, height, width, in_channels = x.shape
  k = kernel.shape[0]
  taps = k * k
  out_channels = kernel.shape[-1]
  if kernel.shape != (k, k, in_channels // groups, out_channels) or in_channels % groups:
    raise ValueError(f"deform_conv: kernel {kernel.shape} does not fit Cin={in_channels}, "
                     f"groups={groups}")
  if out_channels % groups:
    raise ValueError(f"deform_conv: Cout={out_channels} not divisible by groups={groups}")
  if offsets.shape != (batch, height, width, 2 * taps):
    raise ValueError(f"deform_conv: offsets {offsets.shape}, expected "
                     f"{(batch, height, width, 2 * taps)}")
  offsets = offsets.astype(jnp.float32).reshape(batch, height, width, taps, 2)
  tap_a, tap_b = jnp.meshgrid(jnp.arange(k), jnp.arange(k), indexing="ij")
  tap_dy = ((tap_a - k // 2) * dilation).reshape(taps).astype(jnp.float32)  # [T]
  tap_dx = ((tap_b - k // 2) * dilation).reshape(taps).astype(jnp.float32)
  rows = jnp.arange(height, dtype=jnp.float32)[None, :, None, None]
  cols = jnp.arange(width, dtype=jnp.float32)[None, None, :, None]
  sample_y = rows + tap_dy + offsets[..., 0]  # [B, h, w, T]
  sample_x = cols + tap_dx + offsets[..., 1]
  y0 = jnp.floor(sample_y)
  x0 = jnp.floor(sample_x)
  frac_y = sample_y - y0
  frac_x = sample_x - x0
  x_flat = x.reshape(batch, height * width, in_channels)  # [B, h w, Cin]
  sampled = jnp.zeros((batch, height, width, taps, in_channels), x.dtype)
  for corner_y, weight_y in ((y0, 1.0 - frac_y), (y0 + 1.0, frac_y)):
    for corner_x, weight_x in ((x0, 1.0 - frac_x), (x0 + 1.0, frac_x)):
      inside = ((corner_y >= 0) & (corner_y <= height - 1) & (corner_x >= 0)
                & (corner_x <= width - 1))
      weight = jnp.where(inside, weight_y * weight_x, 0.0)  # [B, h, w, T]
      index = (jnp.clip(corner_y, 0, height - 1).astype(jnp.int32) * width
               + jnp.clip(corner_x, 0, width - 1).astype(jnp.int32))  # [B, h, w, T]
      values = jnp.take_along_axis(x_flat, index.reshape(batch, -1, 1), axis=1)  # [B, hwT, Cin]
      values = values.reshape(batch, height, width, taps, in_channels)
      sampled = sampled + values * weight[..., None].astype(x.dtype)
  sampled = sampled.reshape(batch, height, width, taps, groups, in_channels // groups)
  kernel = kernel.astype(x.dtype).reshape(taps, in_channels // groups, groups,
                                          out_channels // groups)  # [T, c, G, o]
  out = jnp.einsum("bhwtgc,tcgo->bhwgo", sampled, kernel)  # [B, h, w, G, Cout / G]
  return out.reshape(batch, height, width, out_channels)


class DeformableConv(nn.Module):
  """3x3 DCN v1 (`deformable=True`) or the grouped 3x3 conv with the same `kernel` param.

  The offset conv (3x3, bias, 2 k k outputs, float32) is zero-initialised (mmcv `init_offset`), so
  at init both forms agree exactly.
  """

  features: int
  kernel_size: int = 3
  groups: int = 4
  deformable: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    in_channels = x.shape[-1]
    if in_channels % self.groups or self.features % self.groups:
      raise ValueError(f"model.encoder.dcn_groups={self.groups} must divide the channels "
                       f"(in {in_channels}, out {self.features})")
    k = self.kernel_size
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (k, k, in_channels // self.groups, self.features), jnp.float32)
    if not self.deformable:
      pad = k // 2
      return jax.lax.conv_general_dilated(
          x, kernel.astype(self.dtype), (1, 1), ((pad, pad), (pad, pad)),
          dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=self.groups)
    offsets = nn.Conv(2 * k * k, (k, k), padding=((k // 2, k // 2),) * 2, dtype=jnp.float32,
                      kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros,
                      name="offset_conv")(x.astype(jnp.float32))
    return deform_conv(x, offsets, kernel, groups=self.groups)


class ASPP(nn.Module):
  """BEVDepth ASPP: 1x1, 3x3 at dilation 6/12/18, global pool branches (features each, BN, ReLU),
  concat -> 1x1 -> BN -> ReLU -> Dropout. `[B, h, w, C] -> [B, h, w, features]`."""

  features: int
  dropout: float = 0.5
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
    def conv_bn_relu(y, kernel, dilation, name):
      y = conv(self.features, kernel, dilation=dilation, dtype=self.dtype,
               kernel_init=he_normal_fan_in, name=f"{name}_conv")(y)
      y = batch_norm(train, dtype=self.dtype, axis_name=self.bn_axis_name, name=f"{name}_bn")(y)
      return nn.relu(y)

    branches = [conv_bn_relu(x, 1, 1, "aspp1")]
    for index, dilation in enumerate((6, 12, 18)):
      branches.append(conv_bn_relu(x, 3, dilation, f"aspp{index + 2}"))
    pooled = jnp.mean(x, axis=(1, 2), keepdims=True)  # [B, 1, 1, C]
    pooled = conv_bn_relu(pooled, 1, 1, "global_pool")
    branches.append(jnp.broadcast_to(pooled, branches[0].shape))
    y = jnp.concatenate(branches, axis=-1)  # [B, h, w, 5 features]
    y = conv_bn_relu(y, 1, 1, "project")
    return nn.Dropout(self.dropout, deterministic=not train, name="dropout")(y)


class CameraSE(nn.Module):
  """Camera MLP + SE gate (paper eq. 1): `x * sigmoid(SE(MLP(cam)))` per channel."""

  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, camera: jax.Array) -> jax.Array:
    channels = x.shape[-1]
    m = nn.relu(nn.Dense(channels, dtype=self.dtype, name="mlp_fc1")(camera))
    m = nn.Dense(channels, dtype=self.dtype, name="mlp_fc2")(m)
    # SELayer: conv_reduce -> ReLU -> conv_expand -> sigmoid (1x1 convs on a 1x1 map = Dense).
    g = nn.relu(nn.Dense(channels, dtype=self.dtype, name="se_reduce")(m))
    g = nn.sigmoid(nn.Dense(channels, dtype=self.dtype, name="se_expand")(g))
    return x * g[:, None, None, :].astype(x.dtype)


class DepthNet(nn.Module):
  """`__call__(x, K, cam_to_ego, train=) -> (depth_logits f32[B,h,w,D], context [B,h,w,C])`.

  Outputs are in the compute dtype; the caller takes the softmax over D in float32.
  """

  image_hw: tuple[int, int]
  depth_bins: int
  context_channels: int = 80
  mid_channels: int = 512
  num_depth_blocks: int = 3
  use_aspp: bool = True
  aspp_dropout: float = 0.5
  dcn: str = "deformable"
  dcn_groups: int = 4
  use_camera_se: bool = True
  dtype: Any = jnp.float32
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, x: jax.Array, K: jax.Array, cam_to_ego: jax.Array, *,
               train: bool) -> tuple[jax.Array, jax.Array]:
    if self.dcn not in DCN_KINDS:
      raise ValueError(f"model.encoder.dcn: expected one of {DCN_KINDS}, got {self.dcn!r}")
    batch = x.shape[0]
    if K.shape != (batch, 3, 3) or cam_to_ego.shape != (batch, 4, 4):
      raise ValueError(f"DepthNet: expected K [{batch}, 3, 3] and cam_to_ego [{batch}, 4, 4], "
                       f"got {K.shape} and {cam_to_ego.shape}")
    x = conv(self.mid_channels, 3, use_bias=True, dtype=self.dtype,
             kernel_init=nn.initializers.lecun_normal(), name="reduce_conv")(x)
    x = batch_norm(train, dtype=self.dtype, axis_name=self.bn_axis_name, name="reduce_bn")(x)
    x = nn.relu(x)  # [B, h, w, M]
    camera = camera_vector(K, cam_to_ego, self.image_hw)  # [B, 16]

    context = x
    depth = x
    if self.use_camera_se:
      context = CameraSE(dtype=self.dtype, name="context_se")(context, camera)
      depth = CameraSE(dtype=self.dtype, name="depth_se")(depth, camera)
    context = nn.Conv(self.context_channels, (1, 1), dtype=self.dtype,
                      name="context_conv")(context)  # [B, h, w, C]

    for index in range(self.num_depth_blocks):
      depth = BasicBlock(self.mid_channels, dtype=self.dtype, bn_axis_name=self.bn_axis_name,
                         name=f"depth_block{index}")(depth, train=train)
    if self.use_aspp:
      depth = ASPP(self.mid_channels, self.aspp_dropout, dtype=self.dtype,
                   bn_axis_name=self.bn_axis_name, name="aspp")(depth, train=train)
    depth = DeformableConv(self.mid_channels, groups=self.dcn_groups,
                           deformable=self.dcn == "deformable", dtype=self.dtype,
                           name="dcn")(depth)
    depth_logits = nn.Conv(self.depth_bins, (1, 1), dtype=self.dtype,
                           name="depth_conv")(depth)  # [B, h, w, D]
    return depth_logits, context
