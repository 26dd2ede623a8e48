"""BEV-ODOM: image pair -> BEV maps -> local correlation -> relative pose T_{t+1<-t}.

    images [B, 2, H, W, 3] -> frames [2B, H, W, 3] (row 2b + t = frame t of pair b)
      encode:    ResNet C2..C5 -> SECOND-FPN [2B, h, w, 4 F] -> DepthNet (depth logits, context)
                 or CompactEncoder (depth logits, context)
                 -> softmax over D (float32)         -> depth_probs [2B, h, w, D], context
      to_bev:    lss.lift_splat (float32) [-> 3x3 conv + norm] [-> L2 per cell]
                                                     -> BEV [2B, X + 2r', Y + 2r', C]
      correlate: F1 = frame t, F2 = frame t+1 -> correlation (float32) [B, X, Y, (2r + 1)^2] [/ C]
      decode:    PoseDecoder (readout "mlp") or flow_fit.flow_fit_pose ("flow_fit")
                 -> {"xy", "cossin"}
      refine:    (model.decoder.refine) F2 resampled under that pose, correlated with F1 again,
                 a second PoseDecoder -> residual, composed (models/refine.py)

`BEVOdom.__call__` is the composition of the four stage methods; each can be run on its own with
`model.apply(stage_variables(variables, "encode"), ..., method="encode")` (the benchmark's model
stages do). Convolutions and dense layers compute in `model_cfg.dtype`; params, lift-splat,
correlation and the pose post-processing are float32. Images are expected ImageNet-normalised RGB.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bevodom_jax import config as config_lib
from bevodom_jax import correlation as correlation_lib
from bevodom_jax import geometry
from bevodom_jax import lowering as lowering_lib
from bevodom_jax import lss
from bevodom_jax.models.compact import OUTPUT_STRIDE as COMPACT_STRIDE
from bevodom_jax.models.compact import CompactEncoder
from bevodom_jax.models.efficientnet_lite import NAME as EFFICIENTNET_LITE
from bevodom_jax.models import flow_fit
from bevodom_jax.models import refine as refine_lib
from bevodom_jax.models.depth_net import DepthNet
from bevodom_jax.models.fpn import SecondFPN
from bevodom_jax.models.pose_decoder import FlowHead, PoseDecoder
from bevodom_jax.models.resnet import ResNet, conv, norm_layer

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
FEATURE_NORMS = ("none", "l2", "centre", "centre_l2")
READOUTS = ("mlp", "flow_fit")
L2_EPS = 1e-6

# The stage methods of `BEVOdom`, in the order `__call__` composes them, and the top-level
# variable names (every collection) each one reads; the names depend on the config (the ResNet
# family has backbone/neck/depth_net, the compact one encoder; bev_* only with a BEV conv).
STAGE_MODULES = {
    "encode": ("backbone", "neck", "depth_net", "encoder"),
    "to_bev": ("bev_conv", "bev_norm"),
    "correlate": (),
    "decode": ("decoder",),
    "flow": ("flow_head",),
    "refine": ("refine_decoder",),
}
STAGES = tuple(STAGE_MODULES)


def compute_dtype(name: str) -> Any:
  if name not in _DTYPES:
    raise ValueError(f"model.dtype: expected one of {sorted(_DTYPES)}, got {name!r}")
  return _DTYPES[name]


def stage_variables(variables: Mapping[str, Any], stage: str) -> dict[str, Any]:
  """The part of `BEVOdom`'s variables that the stage method `stage` reads (collections it has
  nothing in are left out, so "correlate" gets {})."""
  if stage not in STAGE_MODULES:
    raise ValueError(f"stage_variables: expected a stage of {STAGES}, got {stage!r}")
  keep = STAGE_MODULES[stage]
  out = {}
  for collection, tree in variables.items():
    part = {name: value for name, value in tree.items() if name in keep}
    if part:
      out[collection] = part
  return out


def conv_bev(bev: jax.Array, channels: int, norm: str, train: bool, *, dtype: Any,
             bn_axis_name: str | None, lowering: str = "xla") -> jax.Array:
  """One 3x3 conv (zero padding) + norm on each BEV map `[2B, X', Y', C] -> [2B, X', Y', F]`;
  no activation, so the maps keep both signs for the dot product."""
  x = conv(channels, 3, dtype=dtype, lowering=lowering, name="bev_conv")(bev)
  return norm_layer(norm, train, dtype=dtype, axis_name=bn_axis_name, name="bev_norm",
                    lowering=lowering)(x)


def correlate_pairs(corr_cfg: config_lib.CorrelationConfig, bev: jax.Array,
                    occupied: jax.Array | None = None, *,
                    impl: str | None = None) -> tuple[jax.Array, jax.Array | None]:
  """Correlation of each pair's BEV maps (the `correlate` stage; no parameters).

  Args:
    corr_cfg: `model.correlation` (max_shift, halo, normalize).
    bev: f32[2B, X', Y', C], row 2b + t = frame t of pair b (X' = X + 2 r with the halo).
    occupied: optional f32[2B, X', Y', 1], 1 where a cell pooled a frustum point.
    impl: the correlation form (`correlation.IMPLS`; None: `corr_cfg.impl`).
  Returns:
    (corr f32[B, X, Y, (2r + 1)^2] (/ C with corr_cfg.normalize), corr_valid f32[B, X, Y, K]: 1
    where both cells of the shift are occupied; None without `occupied`).
  """
  if bev.ndim != 4 or bev.shape[0] % 2:
    raise ValueError(f"correlate_pairs: expected bev f32[2B, X', Y', C], got {bev.shape}")
  r = corr_cfg.max_shift
  impl = correlation_lib.resolve_impl(corr_cfg.impl if impl is None else impl)
  correlate = (correlation_lib.halo_correlation if corr_cfg.halo
               else correlation_lib.local_correlation)
  pairs = bev.astype(jnp.float32).reshape(-1, 2, *bev.shape[1:])  # [B, 2, X', Y', C]
  corr = correlate(pairs[:, 0], pairs[:, 1], r, impl=impl).astype(jnp.float32)  # [B, X, Y, K]
  if corr_cfg.normalize:
    corr = corr / bev.shape[-1]
  corr_valid = None
  if occupied is not None:
    occupied = occupied.reshape(-1, 2, *occupied.shape[1:])
    corr_valid = correlate(occupied[:, 0], occupied[:, 1], r, impl=impl)  # 1: both cells pooled
  return corr, corr_valid


def chain_frames(images: jax.Array, K: jax.Array, cam_to_ego: jax.Array, chain_length: int):
  """The frames to encode for pairs `images [B, 2, H, W, 3]`.

  chain_length 1: all 2B frames (row 2b + t), and None. chain_length L > 1: the batch is B / L
  chains of L pairs in which pair k's frame t+1 is pair k+1's frame t (`data.pair_chain_length`;
  the input pipeline builds them so), so only L + 1 frames per chain are encoded: returns those
  frames [B / L (L + 1), H, W, 3] (chain c's frames at rows c (L + 1) + 0..L) with their K and
  cam_to_ego, and i32[2B]: the row of each pair's frame t in them (row 2b + t). The result is
  the same as encoding every frame wherever each image's encoding depends on that image alone
  (GroupNorm; BatchNorm would see the statistics of the shared frames).
  """
  batch, _, height, width, _ = images.shape
  if chain_length == 1:
    return (images.reshape(batch * 2, height, width, 3), jnp.repeat(K, 2, axis=0),
            jnp.repeat(cam_to_ego, 2, axis=0), None)
  chains = batch // chain_length
  pairs = images.reshape(chains, chain_length, 2, height, width, 3)
  frames = jnp.concatenate([pairs[:, :1, 0], pairs[:, :, 1]], axis=1)  # [C, L + 1, H, W, 3]
  # Frame 0 of a chain takes its first pair's camera, frame k >= 1 the camera of pair k - 1.
  def take(x):
    per_chain = x.reshape(chains, chain_length, *x.shape[1:])
    return jnp.concatenate([per_chain[:, :1], per_chain], axis=1)
  index = np.arange(chain_length)
  pair_frames = np.stack([index, index + 1], -1)[None] + (chain_length + 1) * np.arange(
      chains)[:, None, None]  # [C, L, 2]
  return (frames.reshape(-1, height, width, 3), take(K).reshape(-1, 3, 3),
          take(cam_to_ego).reshape(-1, 4, 4), jnp.asarray(pair_frames.reshape(-1), jnp.int32))


class ImageEncoder(nn.Module):
  """The `encode` stage: the image network (either encoder family) and the depth distribution.

  `__call__(frames f32[N, H, W, 3], K f32[N, 3, 3], cam_to_ego f32[N, 4, 4], *, train)
  -> (depth_probs f32[N, h, w, D], context f32[N, h, w, C])`, h, w = ceil(H, W / stride).
  Its submodules are named backbone / neck / depth_net (ResNet family) or encoder (compact).
  """

  cfg: config_lib.ModelConfig
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, frames: jax.Array, K: jax.Array, cam_to_ego: jax.Array, *,
               train: bool) -> tuple[jax.Array, jax.Array]:
    cfg, enc, bn_axis = self.cfg, self.cfg.encoder, self.bn_axis_name
    dtype = compute_dtype(cfg.dtype)
    lowering = lowering_lib.resolve(cfg.lowering)
    if frames.ndim != 4 or frames.shape[-1] != 3:
      raise ValueError(f"BEVOdom.encode: expected frames f32[N, H, W, 3], got {frames.shape}")
    num, height, width, _ = frames.shape
    if K.shape != (num, 3, 3) or cam_to_ego.shape != (num, 4, 4):
      raise ValueError(f"BEVOdom.encode: expected K [{num}, 3, 3] and cam_to_ego [{num}, 4, 4], "
                       f"got {K.shape} and {cam_to_ego.shape}")
    image_hw = (height, width)
    K, cam_to_ego = K.astype(jnp.float32), cam_to_ego.astype(jnp.float32)
    if enc.backbone == "compact":
      if (enc.freeze_bn or enc.pretrained) and enc.compact_trunk != EFFICIENTNET_LITE:
        raise ValueError(f"model.encoder.freeze_bn / pretrained: need a ResNet backbone or "
                         f"model.encoder.compact_trunk={EFFICIENTNET_LITE} (the compact "
                         f"encoder's {enc.compact_trunk!r} trunk has no BatchNorm to freeze and "
                         f"no ImageNet weights)")
      if enc.output_stride != COMPACT_STRIDE:
        raise ValueError(f"model.encoder.output_stride: the compact encoder has stride "
                         f"{COMPACT_STRIDE}, got {enc.output_stride}")
      if (enc.lift_rows < 1 or COMPACT_STRIDE % enc.lift_rows
          or (enc.lift_rows > 1 and height % COMPACT_STRIDE)):  # sub-rows must tile the image
        raise ValueError(f"model.encoder.lift_rows: expected a divisor of {COMPACT_STRIDE} (and "
                         f"an image height divisible by {COMPACT_STRIDE}), got {enc.lift_rows} "
                         f"at height {height}")
      if enc.fine_highpass_sigma > 0 and enc.lift_rows == 1:
        raise ValueError("model.encoder.fine_highpass_sigma: the fine embedding exists with "
                         "lift_rows > 1 only")
      encoder = CompactEncoder(enc.base_width, cfg.lss.num_depth_bins, cfg.lss.context_channels,
                               cfg.norm, enc.compact_stem, lift_rows=enc.lift_rows,
                               fine_highpass_sigma=enc.fine_highpass_sigma,
                               zero_init_head=enc.zero_init_head,
                               trunk=enc.compact_trunk, freeze_bn=enc.freeze_bn,
                               lowering=lowering, dtype=dtype,
                               bn_axis_name=bn_axis, name="encoder")
      depth_logits, context = encoder(frames.astype(dtype), train=train)
    else:
      if enc.lift_rows != 1 or enc.fine_highpass_sigma > 0 or enc.zero_init_head:
        raise ValueError("model.encoder.lift_rows / fine_highpass_sigma / zero_init_head: only "
                         "the compact encoder has them")
      backbone = ResNet(enc.backbone, enc.base_width, dtype=dtype, bn_axis_name=bn_axis,
                        name="backbone")
      # freeze_bn: the trunk's BN reads (and keeps) its running statistics; `train` only
      # switches BN in the ResNet, so its scale and bias still get gradients.
      levels = backbone(frames.astype(dtype), train=train and not enc.freeze_bn)  # C2..C5
      neck = SecondFPN(image_hw, enc.fpn_channels, enc.output_stride, dtype=dtype,
                       bn_axis_name=bn_axis, name="neck")
      features = neck(levels, train=train)  # [N, h, w, 4 F]
      depth_net = DepthNet(
          image_hw, cfg.lss.num_depth_bins, cfg.lss.context_channels, enc.depth_net_channels,
          enc.num_depth_blocks, enc.use_aspp, enc.aspp_dropout, enc.dcn, enc.dcn_groups,
          enc.use_camera_se, dtype=dtype, bn_axis_name=bn_axis, name="depth_net")
      depth_logits, context = depth_net(features, K, cam_to_ego, train=train)
    depth_probs = lss.depth_distribution(depth_logits, K, cam_to_ego, image_hw=image_hw,
                                         stride=enc.lift_stride, lss_cfg=cfg.lss)  # [N,h,w,D]
    feature_hw = geometry.feature_hw(image_hw, enc.lift_stride)
    if depth_probs.shape[1:3] != feature_hw:
      raise ValueError(f"BEVOdom: feature map {depth_probs.shape[1:3]} != ceil(image / stride) "
                       f"{feature_hw}")
    return depth_probs, context.astype(jnp.float32)  # [N, h, w, D], [N, h, w, C]


class BEVEncoder(nn.Module):
  """The `to_bev` stage: lift-splat of the crop (+ halo), optional BEV conv + norm (submodules
  bev_conv, bev_norm), optional L2 normalisation per cell.

  `__call__(depth_probs f32[N, h, w, D], context f32[N, h, w, C], K, cam_to_ego, *, image_hw,
  train) -> (bev f32[N, X', Y', C'], occupied f32[N, X', Y', 1])`; `occupied` (no gradient) is 1
  where the lift-splat (before any BEV conv) pooled a frustum point.
  """

  cfg: config_lib.ModelConfig
  bn_axis_name: str | None = None

  @nn.compact
  def __call__(self, depth_probs: jax.Array, context: jax.Array, K: jax.Array,
               cam_to_ego: jax.Array, *, image_hw: tuple[int, int],
               train: bool) -> tuple[jax.Array, jax.Array]:
    cfg, corr_cfg = self.cfg, self.cfg.correlation
    dtype = compute_dtype(cfg.dtype)
    lowering = lowering_lib.resolve(cfg.lowering)
    if corr_cfg.feature_norm not in FEATURE_NORMS:
      raise ValueError(f"model.correlation.feature_norm: expected one of {FEATURE_NORMS}, "
                       f"got {corr_cfg.feature_norm!r}")
    halo = corr_cfg.max_shift if corr_cfg.halo else 0
    bev = lss.lift_splat(depth_probs, context, K.astype(jnp.float32),
                         cam_to_ego.astype(jnp.float32), image_hw=tuple(image_hw),
                         stride=cfg.encoder.lift_stride, lss_cfg=cfg.lss, halo=halo,
                         lowering=lowering)
    # Cells that pooled any frustum point (before any BEV conv), for the flow loss's mask.
    occupied = jax.lax.stop_gradient(
        (jnp.sum(jnp.abs(bev.astype(jnp.float32)), -1, keepdims=True) > 0).astype(jnp.float32))
    if corr_cfg.bev_conv_channels:
      bev = conv_bev(bev.astype(dtype), corr_cfg.bev_conv_channels, cfg.norm, train,
                     dtype=dtype, bn_axis_name=self.bn_axis_name,
                     lowering=lowering)
    if corr_cfg.feature_norm in ("centre", "centre_l2"):
      # Zero-mean over the occupied cells and exactly 0 where no frustum point landed: the
      # frustum's footprint is the same in both frames (it moves with the camera), so with
      # non-zero means or filled-in empty cells it alone makes the zero shift score highest.
      bev = bev.astype(jnp.float32) * occupied
      mean = jnp.sum(bev, (1, 2), keepdims=True) / jnp.maximum(
          jnp.sum(occupied, (1, 2), keepdims=True), 1.0)
      bev = (bev - mean) * occupied
    if corr_cfg.feature_norm in ("l2", "centre_l2"):
      # Cosine correlation: the cell's feature direction matters, not how many points it pooled.
      # x / max(|x|, eps) written so that its gradient stays finite at x = 0 (the empty cells of
      # `centre`): the gradient of a norm at 0 is 0 / 0 (NaN losses, measured).
      bev = bev.astype(jnp.float32)
      sq = jnp.sum(bev * bev, axis=-1, keepdims=True)
      bev = bev * jax.lax.rsqrt(jnp.maximum(sq, L2_EPS * L2_EPS))
    return bev.astype(jnp.float32), occupied


class BEVOdom(nn.Module):
  """The full model; `cfg` is the (hashable) `ModelConfig`.

  `__call__(images f32[B, 2, H, W, 3], K f32[B, 3, 3], cam_to_ego f32[B, 4, 4], *, train,
  chain_length=1) -> (pose, aux)`; the same K / cam_to_ego serve both frames of a pair;
  `chain_length` > 1: the pairs are chains sharing frames, each encoded once (`chain_frames`).
  pose: {"xy": f32[B, 2] metres, "cossin": f32[B, 2] unit}, T_{t+1<-t}.
  aux: "depth_probs" f32[B, 2, h, w, D], "context" f32[B, 2, h, w, C],
       "bev" f32[B, 2, X + 2 halo, Y + 2 halo, C] (crop + halo, after the optional BEV conv and
       feature normalisation), "corr" f32[B, X, Y, K] (after the optional / C), "corr_valid"
       f32[B, X, Y, K] (1 where both cells of the shift pooled frustum points), "first_pose"
       (the first estimate T1 of `decode`; the pose itself without model.decoder.refine);
       with model.decoder.flow_head also "flow" f32[B, X, Y, 2] (regressed shift per cell, cells).
  Training needs `mutable=["batch_stats"]` and, with ASPP dropout, `rngs={"dropout": key}`.
  `bn_axis_name`: mesh axis every BatchNorm reduces its statistics over (the shard_map train step;
  None under plain jit, where BN already sees the global batch).

  `__call__` composes the stage methods below on the frames [2B, H, W, 3] (row 2b + t), with K
  and cam_to_ego repeated per frame (K2, cam_to_ego2); each stage runs alone through
  `model.apply(stage_variables(variables, name), ..., method=name)`:
    encode(frames f32[2B, H, W, 3], K2, cam_to_ego2, *, train) -> (depth_probs, context)
    to_bev(depth_probs, context, K2, cam_to_ego2, *, image_hw, train) -> (bev, occupied)
    correlate(bev, occupied=None, *, impl=None) -> (corr, corr_valid or None)
    decode(corr, corr_valid=None, *, train) -> pose
    flow(corr, *, train) -> flow f32[B, X, Y, 2]     (only with model.decoder.flow_head)
    refine(bev, occupied, pose, *, train) -> pose   (only with model.decoder.refine)
  The stages' submodules share this module's scope, so the variable tree is flat: backbone, neck,
  depth_net (ResNet family) or encoder (compact), bev_conv, bev_norm (with a BEV conv), decoder,
  flow_head (with flow_head), refine_decoder (with refine).
  """

  cfg: config_lib.ModelConfig
  bn_axis_name: str | None = None

  def setup(self):
    self.image_encoder = ImageEncoder(self.cfg, self.bn_axis_name)
    self.bev_encoder = BEVEncoder(self.cfg, self.bn_axis_name)
    # The stage modules name their submodules at this module's level (backbone, ..., bev_norm).
    nn.share_scope(self, self.image_encoder)
    nn.share_scope(self, self.bev_encoder)
    dec = self.cfg.decoder
    if dec.readout not in READOUTS:
      raise ValueError(f"model.decoder.readout: expected one of {READOUTS}, got {dec.readout!r}")
    if dec.refine and dec.readout != "mlp":
      raise ValueError(f"model.decoder.refine needs readout 'mlp', got {dec.readout!r}")
    if dec.flow_head:
      self.flow_head = FlowHead(dec.flow_head_channels, dtype=compute_dtype(self.cfg.dtype),
                                bn_axis_name=self.bn_axis_name, norm=self.cfg.norm)
    if dec.readout == "flow_fit":
      return  # no parameters
    decoder = lambda max_dist_m: PoseDecoder(
        dec.conv_channels, dec.conv_strides, dec.use_batchnorm, dec.input_batchnorm,
        dec.mlp_width, dec.head_width, max_dist_m, dtype=compute_dtype(self.cfg.dtype),
        bn_axis_name=self.bn_axis_name, norm=self.cfg.norm,
        identity_rotation_init=dec.identity_rotation_init,
        rotation_kernel_scale=dec.rotation_kernel_scale,
        input_softmax_temperature=dec.input_softmax_temperature,
        pooled_temperature=dec.pooled_temperature,
        lowering=lowering_lib.resolve(self.cfg.lowering))
    self.decoder = decoder(dec.max_dist_m)
    if dec.refine:
      self.refine_decoder = decoder(dec.refine_max_dist_m)

  def encode(self, frames: jax.Array, K: jax.Array, cam_to_ego: jax.Array, *,
             train: bool) -> tuple[jax.Array, jax.Array]:
    """frames f32[N, H, W, 3], K f32[N, 3, 3], cam_to_ego f32[N, 4, 4] -> (depth_probs
    f32[N, h, w, D], context f32[N, h, w, C]); see `ImageEncoder`."""
    return self.image_encoder(frames, K, cam_to_ego, train=train)

  def to_bev(self, depth_probs: jax.Array, context: jax.Array, K: jax.Array,
             cam_to_ego: jax.Array, *, image_hw: tuple[int, int],
             train: bool) -> tuple[jax.Array, jax.Array]:
    """-> (bev f32[N, X', Y', C'], occupied f32[N, X', Y', 1]); `image_hw` (static) is the
    network input (H, W) of `encode`; see `BEVEncoder`."""
    return self.bev_encoder(depth_probs, context, K, cam_to_ego, image_hw=image_hw, train=train)

  def correlate(self, bev: jax.Array, occupied: jax.Array | None = None, *,
                impl: str | None = None) -> tuple[jax.Array, jax.Array | None]:
    """bev f32[2B, X', Y', C] (row 2b + t) -> (corr f32[B, X, Y, K], corr_valid or None); see
    `correlate_pairs`."""
    return correlate_pairs(self.cfg.correlation, bev, occupied, impl=impl)

  def decode(self, corr: jax.Array, corr_valid: jax.Array | None = None, *, train: bool) -> dict:
    """corr f32[B, X, Y, K] (+ corr_valid, read by readout "flow_fit") -> {"xy": f32[B, 2],
    "cossin": f32[B, 2]}."""
    dec = self.cfg.decoder
    if dec.readout == "flow_fit":
      return flow_fit.flow_fit_pose(corr, corr_valid, self.cfg.lss, self.cfg.correlation.max_shift,
                                    temperature=dec.flow_fit_temperature,
                                    robust_iters=dec.flow_fit_robust_iters,
                                    local=dec.flow_fit_local)
    return self.decoder(corr, corr_valid, train=train)

  def flow(self, corr: jax.Array, *, train: bool) -> jax.Array:
    """corr f32[B, X, Y, K] -> the regressed shift of every crop cell f32[B, X, Y, 2] (cells;
    only with model.decoder.flow_head; `FlowHead`)."""
    return self.flow_head(corr, train=train)

  def refine(self, bev: jax.Array, occupied: jax.Array, pose: dict, *, train: bool) -> dict:
    """bev f32[2B, X', Y', C], occupied f32[2B, X', Y', 1] (row 2b + t), pose (T1, from
    `decode`) -> T1 R: frame t+1's maps resampled under T1 (held fixed), correlated with frame
    t's again, R read by the refine decoder (`models.refine`; only with model.decoder.refine)."""
    halo = self.cfg.correlation.max_shift if self.cfg.correlation.halo else 0
    first = jax.tree.map(jax.lax.stop_gradient, pose)
    pairs = lambda x: x.reshape(-1, 2, *x.shape[1:])
    warp = lambda x: refine_lib.warp_next_frame(pairs(x)[:, 1], first, self.cfg.lss, halo)
    stack = lambda x, warped: jnp.stack([pairs(x)[:, 0], warped], 1).reshape(x.shape)
    # A resampled cell counts as pooled where its four corners were (bilinear weight ~1).
    occupied_next = (warp(occupied) > 1.0 - 1e-3).astype(jnp.float32)
    corr, corr_valid = self.correlate(stack(bev, warp(bev)), stack(occupied, occupied_next))
    return refine_lib.compose(pose, self.refine_decoder(corr, corr_valid, train=train))

  def __call__(self, images: jax.Array, K: jax.Array, cam_to_ego: jax.Array, *,
               train: bool, chain_length: int = 1) -> tuple[dict, dict]:
    if images.ndim != 5 or images.shape[1] != 2 or images.shape[-1] != 3:
      raise ValueError(f"BEVOdom: expected images f32[B, 2, H, W, 3], got {images.shape}")
    batch, _, height, width, _ = images.shape
    if K.shape != (batch, 3, 3) or cam_to_ego.shape != (batch, 4, 4):
      raise ValueError(f"BEVOdom: expected K [{batch}, 3, 3] and cam_to_ego [{batch}, 4, 4], "
                       f"got {K.shape} and {cam_to_ego.shape}")
    if chain_length < 1 or batch % chain_length:
      raise ValueError(f"BEVOdom: chain_length (data.pair_chain_length) must divide the "
                       f"(per-device) batch {batch}, got {chain_length}")
    K, cam_to_ego = K.astype(jnp.float32), cam_to_ego.astype(jnp.float32)
    frames, K2, cam_to_ego2, pair_frames = chain_frames(images, K, cam_to_ego, chain_length)

    depth_probs, context = self.encode(frames, K2, cam_to_ego2, train=train)
    bev, occupied = self.to_bev(depth_probs, context, K2, cam_to_ego2, image_hw=(height, width),
                                train=train)
    if pair_frames is not None:  # each pair's two maps, row 2b + t as without sharing
      depth_probs, context, bev, occupied = (
          jnp.take(x, pair_frames, axis=0) for x in (depth_probs, context, bev, occupied))
    corr, corr_valid = self.correlate(bev, occupied)
    pose = self.decode(corr, corr_valid, train=train)
    first_pose = pose
    if self.cfg.decoder.refine:
      pose = self.refine(bev, occupied, pose, train=train)
    aux = {
        "depth_probs": depth_probs.reshape(batch, 2, *depth_probs.shape[1:]),
        "context": context.reshape(batch, 2, *context.shape[1:]),
        "bev": bev.reshape(batch, 2, *bev.shape[1:]),  # [B, 2, X', Y', C]
        "corr": corr,
        "corr_valid": corr_valid,
        "first_pose": first_pose,  # T1 (the pose itself without refinement)
    }
    if self.cfg.decoder.flow_head:
      aux["flow"] = self.flow(corr, train=train)
    return pose, aux
