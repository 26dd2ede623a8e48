"""BEV-ODOM: image pair -> BEV maps -> local correlation -> relative pose T_{t+1<-t}.

    images [B, 2, H, W, 3] -> [2B, H, W, 3] (row 2b + t = frame t of pair b)
      -> ResNet C2..C5 -> SECOND-FPN [2B, h, w, 4 F] -> DepthNet (depth logits, context)
      -> softmax over D (float32) -> lss.lift_splat (float32) -> BEV [2B, X + 2r', Y + 2r', C]
      -> F1 = frame t, F2 = frame t+1 -> correlation (float32) [B, X, Y, (2r + 1)^2] [/ C]
      -> PoseDecoder -> {"xy", "cossin"}

Convolutions and dense layers compute in `model_cfg.dtype`; params, lift-splat, correlation and
the pose post-processing are float32. Images are expected ImageNet-normalised RGB.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from bevodom_jax import config as config_lib
from bevodom_jax import correlation as correlation_lib
from bevodom_jax import lss
from bevodom_jax.models.depth_net import DepthNet
from bevodom_jax.models.fpn import SecondFPN
from bevodom_jax.models.pose_decoder import PoseDecoder
from bevodom_jax.models.resnet import ResNet

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def compute_dtype(name: str) -> Any:
  if name not in _DTYPES:
    raise ValueError(f"model.dtype: expected one of {sorted(_DTYPES)}, got {name!r}")
  return _DTYPES[name]


class BEVOdom(nn.Module):
  """The full model; `cfg` is the (hashable) `ModelConfig`.

  `__call__(images f32[B, 2, H, W, 3], K f32[B, 3, 3], cam_to_ego f32[B, 4, 4], *, train)
  -> (pose, aux)`; the same K / cam_to_ego serve both frames of a pair.
  pose: {"xy": f32[B, 2] metres, "cossin": f32[B, 2] unit}, T_{t+1<-t}.
  aux: "depth_probs" f32[B, 2, h, w, D], "context" f32[B, 2, h, w, C],
       "bev" f32[B, 2, X + 2 halo, Y + 2 halo, C] (crop + halo), "corr" f32[B, X, Y, K]
       (after the optional / C).
  Training needs `mutable=["batch_stats"]` and, with ASPP dropout, `rngs={"dropout": key}`.
  `bn_axis_name`: mesh axis every BatchNorm reduces its statistics over (the shard_map train step;
  None under plain jit, where BN already sees the global batch).
  """

  cfg: config_lib.ModelConfig
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, images: jax.Array, K: jax.Array, cam_to_ego: jax.Array, *,
               train: bool) -> tuple[dict, dict]:
    cfg = self.cfg
    bn_axis = self.bn_axis_name
    enc = cfg.encoder
    dtype = compute_dtype(cfg.dtype)
    if images.ndim != 5 or images.shape[1] != 2 or images.shape[-1] != 3:
      raise ValueError(f"BEVOdom: expected images f32[B, 2, H, W, 3], got {images.shape}")
    batch, _, height, width, _ = images.shape
    if K.shape != (batch, 3, 3) or cam_to_ego.shape != (batch, 4, 4):
      raise ValueError(f"BEVOdom: expected K [{batch}, 3, 3] and cam_to_ego [{batch}, 4, 4], "
                       f"got {K.shape} and {cam_to_ego.shape}")
    image_hw = (height, width)
    frames = images.reshape(batch * 2, height, width, 3)  # [2B, H, W, 3], row 2b + t
    K2 = jnp.repeat(K.astype(jnp.float32), 2, axis=0)  # [2B, 3, 3]
    cam_to_ego2 = jnp.repeat(cam_to_ego.astype(jnp.float32), 2, axis=0)  # [2B, 4, 4]

    backbone = ResNet(enc.backbone, enc.base_width, dtype=dtype, bn_axis_name=bn_axis,
                      name="backbone")
    levels = backbone(frames.astype(dtype), train=train)  # C2..C5
    neck = SecondFPN(image_hw, enc.fpn_channels, enc.output_stride, dtype=dtype,
                     bn_axis_name=bn_axis, name="neck")
    features = neck(levels, train=train)  # [2B, h, w, 4 F]
    depth_net = DepthNet(
        image_hw, cfg.lss.num_depth_bins, cfg.lss.context_channels, enc.depth_net_channels,
        enc.num_depth_blocks, enc.use_aspp, enc.aspp_dropout, enc.dcn, enc.dcn_groups,
        enc.use_camera_se, dtype=dtype, bn_axis_name=bn_axis, name="depth_net")
    depth_logits, context = depth_net(features, K2, cam_to_ego2, train=train)
    depth_probs = lss.depth_distribution(depth_logits, K2, cam_to_ego2, image_hw=image_hw,
                                         stride=enc.output_stride, lss_cfg=cfg.lss)  # [2B,h,w,D]
    context = context.astype(jnp.float32)  # [2B, h, w, C]
    feature_hw = (math.ceil(height / enc.output_stride), math.ceil(width / enc.output_stride))
    if depth_probs.shape[1:3] != feature_hw:
      raise ValueError(f"BEVOdom: feature map {depth_probs.shape[1:3]} != ceil(image / stride) "
                       f"{feature_hw}")

    max_shift = cfg.correlation.max_shift
    halo = max_shift if cfg.correlation.halo else 0
    bev = lss.lift_splat(depth_probs, context, K2, cam_to_ego2, image_hw=image_hw,
                         stride=enc.output_stride, lss_cfg=cfg.lss, halo=halo)
    bev = bev.astype(jnp.float32).reshape(batch, 2, *bev.shape[1:])  # [B, 2, X', Y', C]
    bev_t, bev_t1 = bev[:, 0], bev[:, 1]
    if cfg.correlation.halo:
      corr = correlation_lib.halo_correlation(bev_t, bev_t1, max_shift)
    else:
      corr = correlation_lib.local_correlation(bev_t, bev_t1, max_shift)
    corr = corr.astype(jnp.float32)  # [B, X, Y, K]
    if cfg.correlation.normalize:
      corr = corr / bev.shape[-1]

    dec = cfg.decoder
    pose = PoseDecoder(dec.conv_channels, dec.conv_strides, dec.use_batchnorm,
                       dec.input_batchnorm, dec.mlp_width, dec.head_width, dec.max_dist_m,
                       dtype=dtype, bn_axis_name=bn_axis, name="decoder")(corr, train=train)
    h, w = feature_hw
    aux = {
        "depth_probs": depth_probs.reshape(batch, 2, h, w, -1),
        "context": context.reshape(batch, 2, h, w, -1),
        "bev": bev,
        "corr": corr,
    }
    return pose, aux
