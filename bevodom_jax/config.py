"""Configs as code: frozen nested dataclasses, presets, dotted overrides.

Every config is hashable, so a sub-config can be a static argument of `jax.jit`. Functions get the
sub-config they need (`cfg.model.lss`), never the whole `Config`.

Presets live in `experiments/configs/kitti.py` (`get_config(name)`); this module holds the schema,
the paper's defaults and the override machinery.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from typing import Any


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """Where the frames come from and how pairs are drawn."""

  # Empty: use the embedded synthetic world (generated and cached under `synthetic_root`).
  kitti_root: str = ""
  synthetic_root: str = "runs/cache/synthetic"
  # TFRecord root: a per-sequence cache folder (`<seq>/` each) or a single-folder dataset; empty:
  # the run's `$BEVODOM_CACHE` (else runs/cache)`/tfrecords/<root name>-<hash>` (data_prep.kitti).
  tfrecord_root: str = ""
  train_sequences: tuple[str, ...] = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
  test_sequences: tuple[str, ...] = ("09", "10")
  # Frames per synthetic sequence; 0 keeps the generator's per-sequence defaults.
  synthetic_frames: int = 0
  synthetic_seed: int = 0
  # Look of the synthetic world (`data_prep.synthetic` styles: palettes, textures, densities,
  # markings); another style is a held-out world of another look.
  synthetic_style: str = "default"
  # Network input size (H, W); images are resized to it and K follows (docs/reference.md §1.1).
  image_hw: tuple[int, int] = (384, 1216)
  # Rows of the recorded frame kept before resizing to image_hw, as fractions of its height
  # [top, bottom); K follows (cy shifts by the rows cut). (0, 1): the whole frame (paper). A level
  # camera sees the road below the horizon row cy, so a band from just above it gives the BEV
  # more feature rows on the ground for the same pixels (DESIGN.md, "Learning on CPU").
  image_rows: tuple[float, float] = (0.0, 1.0)
  # Training pairs: (i, j) with GT ego distance in [min, max] metres.
  pair_min_dist_m: float = 0.0
  pair_max_dist_m: float = 3.0
  # Partners at most this many frames apart as well (0: no limit; e.g. 6 keeps a stopped car's
  # pairs to its neighbours instead of every frame of the stop).
  pair_max_frames: int = 0
  # "both": j before or after i (the authors' "_bi" lists); "forward": j after i only, the
  # direction of the test pairs (CPU presets: the sign of the motion need not be learned first).
  pair_direction: str = "both"
  # Chance of drawing j from the large-rotation list (docs/reference.md §6: 0.5 DW KITTI, 0.7 v2).
  rotation_prob: float = 0.5
  # A pair is "large rotation" when its |yaw| lies in this band (degrees).
  rotation_min_deg: float = 15.0
  rotation_max_deg: float = 45.0
  # Turn oversampling (not the authors'; DESIGN.md deviation 21): every epoch, frames with a
  # large-rotation candidate draw this many more partners (by the same rule), so turns make up
  # more of the training pairs. 0: one pair per frame (the authors').
  rotation_repeat: int = 0
  # Chance that a training pair is seen mirrored left-right (images flipped, K and cam_to_ego
  # mirrored, (x, y, yaw) -> (x, -y, -yaw)): left and right turns equally often whatever the
  # drives' balance. 0 = the authors' setup (no augmentation); DESIGN.md deviation 18.
  mirror_prob: float = 0.0
  # Frame sharing: > 1 draws the training pairs as chains of this many consecutive pairs, pair
  # k + 1 starting at pair k's second frame (each step a fresh partner draw), one mirror flag per
  # chain; the train step encodes each chain's L + 1 frames once instead of 2 L (DESIGN.md,
  # deviation 20). Must divide the per-device batch. 1: independent pairs (the authors').
  pair_chain_length: int = 1
  # Evaluation: consecutive pairs of the sequence subsampled every `eval_frame_step` frames;
  # per-sequence overrides as "09:2,10:3" (the authors' KITTI protocol).
  eval_frame_step: int = 2
  eval_frame_step_overrides: tuple[str, ...] = ("09:2", "10:3")
  shuffle_buffer: int = 2048
  prefetch: int = 2
  num_parallel_calls: int = 2
  # The training stream keeps this host's training frames decoded (at `image_hw`, uint8) in
  # memory after their first pass when they fit in this many MiB, so later epochs decode no PNG:
  # the same batches, the decode's CPU time left to the train step (DESIGN.md, "Frame cache").
  # 0: decode every epoch (what a larger set does anyway).
  frame_cache_mb: int = 2048


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
  """ResNet + SECOND-FPN + DepthNet (camera MLP/SE, depth and context heads)."""

  # resnet18 | resnet34 | resnet50 | compact. "compact" (models/compact.py; CPU presets) replaces
  # ResNet + FPN + DepthNet by a stride-8 stem + 3 BasicBlocks + a 1x1 depth/context head.
  backbone: str = "resnet50"
  # Stem of the compact encoder: "patch4" (4 x 4 patches, one dense layer) or "conv5".
  compact_stem: str = "patch4"
  # Trunk of the compact encoder: "basic" (stem + 3 BasicBlocks) or "efficientnet_lite0"
  # (EfficientNet-Lite0 to stride 8, 40 channels; ImageNet weights through `pretrained`,
  # docs/pretrained.md).
  compact_trunk: str = "basic"
  # Compact encoder: its 1x1 head emits `lift_rows` sub-rows per stride-8 feature row (depth to
  # space), so the lift sees rows 8 / lift_rows pixels apart while the blocks stay at stride 8.
  # Ground points of a forward motion only line up between frames when the lifted rows are dense
  # enough on the road (DESIGN.md "Learning on CPU"). 1: off.
  lift_rows: int = 1
  # With lift_rows > 1: > 0 makes the fine embedding read, per lifted cell, the mean of the
  # image minus its Gaussian blur of this sigma (pixels of the network input): a fixed band-pass
  # whose BEV maps match at the true shift from step 0. 0: the raw pixels of each patch.
  fine_highpass_sigma: float = 0.0
  # Compact encoder: its 1x1 head starts at zero, so at init the depth is the depth prior and
  # the context the fine embedding alone (random head outputs hide the match; DESIGN.md).
  zero_init_head: bool = False
  # Width of the first ResNet stage (64 in torchvision); smaller for CPU presets.
  base_width: int = 64
  # Channels of each of the 4 FPN levels; concatenated -> 4 x fpn_channels at the output stride.
  fpn_channels: int = 128
  output_stride: int = 16  # 16 (paper), 8 or 4 (docs/reference.md §2.1)
  depth_net_channels: int = 512
  num_depth_blocks: int = 3  # BasicBlocks in the depth branch
  use_aspp: bool = True
  aspp_dropout: float = 0.5
  # "deformable": deformable conv v1 (bilinear gathers); "grouped": grouped 3x3 conv (DCN at init).
  dcn: str = "deformable"
  dcn_groups: int = 4
  use_camera_se: bool = True
  # ImageNet weights for the ResNet backbone, or the compact encoder's EfficientNet-Lite0 trunk
  # (docs/pretrained.md): a folder written by
  # `python -m bevodom_jax.pretrained convert`, or the torchvision .pth / timm .safetensors file
  # itself (converted on first use into the run cache). Empty: random init.
  pretrained: str = ""
  # The backbone's BatchNorm uses its running statistics in training too and never updates them
  # (mmdet `norm_eval`); its scale and bias still train. Models trained at small batches keep
  # the ImageNet statistics this way.
  freeze_bn: bool = False

  @property
  def lift_stride(self) -> tuple[int, int]:
    """(row, column) stride of the feature map that is lifted (finer rows with `lift_rows`)."""
    return self.output_stride // self.lift_rows, self.output_stride


@dataclasses.dataclass(frozen=True)
class LSSConfig:
  """Depth bins, BEV grid and the crop the correlation sees."""

  depth_min_m: float = 2.0
  depth_max_m: float = 58.0
  depth_step_m: float = 0.5
  # "linear": bins depth_min_m + depth_step_m * k (paper); "log": `depth_log_bins` bins spaced
  # geometrically from depth_min_m to depth_max_m (each ~the same fraction of its depth, as the
  # image's own depth resolution falls with distance; DESIGN.md "Learning on CPU").
  depth_spacing: str = "linear"
  depth_log_bins: int = 32
  context_channels: int = 80  # C_B
  # Full BEV grid, ego frame (x forward, y left): cell (i, j) covers
  # [grid_min_x + i * cell, +cell) x [grid_min_y + j * cell, +cell).
  grid_min_m: tuple[float, float] = (-51.2, -51.2)
  cell_m: float = 0.8
  grid_shape: tuple[int, int] = (128, 128)
  z_range_m: tuple[float, float] = (-5.0, 3.0)
  # Crop in cell indices of the full grid: x cells [crop_x0, crop_x0 + crop_shape[0]) etc.
  # Paper: 32 x 64 ahead of the camera = x in [0, 25.6) m, y in [-25.6, 25.6) m.
  crop_x0: int = 64
  crop_y0: int = 32
  crop_shape: tuple[int, int] = (32, 64)
  # Splat implementation (bevodom_jax/lss.py; same result): "columns" (rows of a column summed
  # first when the cells do not depend on the image row, a level camera; else "matmul"; the
  # fastest in README "Benchmarks"), "matmul" (fused, never forms C x D x h x w), "segment_sum",
  # "scatter_add", "cumsum" (LSS QuickCumsum, the PyTorch baseline).
  splat: str = "columns"
  # Depth prior added to the depth logits (no depth labels: geometry only). "none": the paper.
  # "ground": log N(ground depth, sigma) for pixels whose ray meets the ground plane z = ground_z_m
  # inside the depth range, flat elsewhere; the net learns to move mass off it (DESIGN.md).
  depth_prior: str = "none"
  ground_z_m: float = -1.65  # ego z of the road (KITTI rig: camera 1.65 m above it)
  depth_prior_sigma_m: float = 1.0

  @property
  def num_depth_bins(self) -> int:
    if self.depth_spacing == "log":
      return self.depth_log_bins
    return int(round((self.depth_max_m - self.depth_min_m) / self.depth_step_m))


@dataclasses.dataclass(frozen=True)
class CorrelationConfig:
  max_shift: int = 3  # r; (2r + 1)^2 displacements
  # True: pool the crop with an r-cell halo, correlate, keep the centre (no zero-padding artefacts
  # at the crop border; BEV-ODOM2 style). False: zero padding at the crop border (v1 paper).
  halo: bool = True
  # Divide by C (a deviation from the authors' unnormalised op, docs/reference.md §4 scale note).
  normalize: bool = True
  # Channels of one 3x3 conv + norm applied to each BEV map before correlating; 0: none (paper).
  bev_conv_channels: int = 0
  # Per-cell feature normalisation before correlating: "none" (paper), "l2" (cosine correlation),
  # "centre" (per channel minus its mean over the occupied cells; cells no frustum point reached
  # set to 0, also after a BEV conv), "centre_l2" (centre, then l2).
  feature_norm: str = "none"
  # The correlation's form (`bevodom_jax/correlation.py`; same result): "auto" (the backend's
  # `FASTEST_IMPL`, measured at the paper's shapes), "slice", "banded" or "roll". Which is fastest
  # depends on the shape as well (the CPU presets set "slice"; DESIGN.md "Benchmarks and kernel
  # defaults").
  impl: str = "auto"


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
  """Convs over the correlation volume -> flatten -> MLP -> (x, y) and (cos, sin) heads."""

  conv_channels: tuple[int, ...] = (64, 32, 8)
  conv_strides: tuple[int, ...] = (2, 1, 1)
  use_batchnorm: bool = True  # BN + LeakyReLU after each conv (the authors' `use_leakyrelu_bn`)
  # BN over the correlation channels before the first conv (not in the authors' code;
  # docs/reference.md §4 scale
  # note: sum-pooled BEV cells make the correlation scale scene-dependent).
  input_batchnorm: bool = True
  mlp_width: int = 512
  head_width: int = 64
  max_dist_m: float = 4.0  # translation = tanh(.) * max_dist_m; keep > pair_max_dist_m
  # Start the rotation head at the identity (cos, sin) ~ (1, 0): small last-layer weights and a
  # bias of (1, 0). With the default init the first yaw is random, and the L1 rotation loss
  # has a local minimum at 180 deg (|sin| is V-shaped there), where GroupNorm-decoder runs got
  # stuck (DESIGN.md, "Learning on CPU"). False: the authors' default init.
  identity_rotation_init: bool = False
  # With identity_rotation_init: the variance scale (fan-in, normal) of the rotation head's last
  # kernel. Tiny (1e-4) starts every yaw at ~0 but starves the head's hidden layer of gradient:
  # at 1,000 steps its units were nearly all in the leaky side and the `cpu` network output one
  # turn direction only (DESIGN.md, "Learning on CPU", fifth round).
  rotation_kernel_scale: float = 1e-4
  # > 0: the decoder reads softmax(corr / T) over the shifts of each cell (a per-cell matching
  # distribution, what the flow loss supervises) instead of the raw correlation. 0: raw (paper).
  input_softmax_temperature: float = 0.0
  # > 0: the MLP also reads the matching pooled over the map (pose_decoder.pooled_matching: the
  # mean per-cell softmax(corr / T) and the softmax of the mean corr / T over the cells whose
  # every shift has features), 2 (2r + 1)^2 numbers. 0: off (paper).
  pooled_temperature: float = 0.0
  # How the pose is read out of the correlation volume: "mlp" (the convs + MLP above, paper) or
  # "flow_fit" (no parameters: soft-argmax shift per cell, then a weighted rigid fit over the
  # crop's cells, models/flow_fit.py; DESIGN.md "Learning on CPU").
  readout: str = "mlp"
  # Soft-argmax temperature of "flow_fit"; keep it equal to loss.flow_temperature, so that the
  # fit reads the expectation of the distribution the flow loss trains.
  flow_fit_temperature: float = 0.1
  flow_fit_robust_iters: int = 2  # Cauchy re-weightings (scale: one cell) after the first fit
  # > 0: soft-argmax only over the shifts within this many cells of each cell's best shift.
  flow_fit_local: int = 0
  # One refinement stage (models/refine.py; DESIGN.md deviation 23; readout "mlp"): frame t+1's
  # BEV maps resampled (bilinear) at where the first estimate T1 moves frame t's cells, correlated
  # again with frame t's, and a second decoder of the same layout ("refine_decoder", its own
  # weights) reads the residual motion R; the output is T1 R. T1 is held fixed for the resampling.
  # False: one pass (paper).
  refine: bool = False
  refine_max_dist_m: float = 1.0  # the residual's translation = tanh(.) * this
  # BEV-ODOM2's form of dense supervision (DESIGN.md, "Dense correlation supervision"): a small
  # conv head on the correlation volume regresses every crop cell's shift (cells; aux "flow"),
  # trained by `loss.flow_head_weight` x its end-point error. Convs 3x3 of these widths (norm +
  # LeakyReLU), then a 1x1 to (dx, dy). Its own weights ("flow_head"); the pose does not read it.
  flow_head: bool = False
  flow_head_channels: tuple[int, ...] = (32, 32)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  encoder: EncoderConfig = EncoderConfig()
  lss: LSSConfig = LSSConfig()
  correlation: CorrelationConfig = CorrelationConfig()
  decoder: DecoderConfig = DecoderConfig()
  # Compute dtype of convolutions/matmuls ("float32" or "bfloat16"); params stay float32.
  dtype: str = "float32"
  # Normalisation layers of the encoder, the BEV conv and the decoder: "batch" (paper) or "group"
  # (GroupNorm, 8 groups; per example).
  norm: str = "batch"
  # How some ops are lowered, the same function either way (`bevodom_jax.lowering`): "xla" (plain
  # ops), "explicit" (forms written for XLA:CPU) or "auto" (the backend's fastest, measured).
  lowering: str = "auto"


@dataclasses.dataclass(frozen=True)
class LossConfig:
  # "relative": L1(R_pred^T R_gt - I) (authors' code); "absolute": L1(R_pred - R_gt) (paper eq. 4).
  rotation_form: str = "relative"
  rotation_weight: float = 10.0  # alpha
  # Dense supervision of the correlation volume from the GT pose (not in BEV-ODOM v1; DESIGN.md
  # "Dense correlation supervision"): per crop cell, cross-entropy of softmax(corr / temperature)
  # over the (2r + 1)^2 shifts against the bilinear weights of the cell's GT shift, plus
  # `flow_epe_weight` x the end-point error of its soft-argmax (cells). 0: off (paper).
  flow_weight: float = 0.0
  flow_temperature: float = 0.1
  flow_epe_weight: float = 0.0
  # Linear ramp of the flow weight to `flow_weight_end` over `flow_anneal_steps` (0: constant).
  flow_weight_end: float = 0.0
  flow_anneal_steps: int = 0
  # BEV-ODOM2's form (needs model.decoder.flow_head): weight of the mean end-point error (cells)
  # of the regressed flow against the same GT shifts, over the same cells as the loss above
  # (BEV-ODOM2: 0.1, every cell). 0: off.
  flow_head_weight: float = 0.0
  # With model.decoder.refine: weight of the same pose loss on the first estimate T1 (the final
  # T1 R always has weight 1). Without it the first decoder learns only through the final pose.
  refine_first_weight: float = 1.0


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  steps: int = 100_000
  batch_size: int = 16  # global, in pairs
  learning_rate: float = 1e-4
  weight_decay: float = 1e-4  # coupled L2: add_decayed_weights then adam (docs/reference.md §6)
  # Exponential decay: lr * lr_decay ** (step / lr_decay_steps) (authors: 0.95 per epoch).
  lr_decay: float = 0.95
  lr_decay_steps: int = 1000
  warmup_steps: int = 0
  grad_clip_norm: float = 0.0  # 0: off
  # > 0: keep an exponential moving average of the params (decay per step, warmed up as
  # min(decay, (1 + step) / (10 + step))); evaluation, prediction and export use it. 0: off.
  ema_decay: float = 0.0
  seed: int = 0
  checkpoint_every: int = 1000
  keep_checkpoints: int = 3
  log_every: int = 50
  eval_every: int = 0  # 0: only at the end
  # Stop with a clear error on NaN/inf loss or gradients.
  halt_on_nonfinite: bool = True
  # Train/eval step form (bevodom_jax/train/step.py): "shard_map" (per-device body, explicit pmean;
  # only all-reduce collectives) or "jit" (GSPMD partitions the global-batch body).
  step_form: str = "shard_map"
  # The part that can start pretrained (the ResNet backbone, or the compact encoder's Lite trunk)
  # gets zero updates for the first N steps (BEV-ODOM2 holds its pretrained parts for 2,000);
  # Adam's moments see its gradients meanwhile. 0: off.
  freeze_backbone_steps: int = 0


@dataclasses.dataclass(frozen=True)
class MeshConfig:
  num_devices: int = 0  # 0: all visible devices
  # Multi-host: empty / -1 means "from the environment" (SLURM, TPU, JAX_COORDINATOR_ADDRESS ...).
  coordinator_address: str = ""
  num_processes: int = -1
  process_id: int = -1


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  batch_size: int = 8
  # Also run the classical OpenCV baseline and the mean-motion predictor.
  baselines: bool = True
  # Scale drift segments: consecutive stretches of this much GT path (paper eq. 5; our choice).
  scale_segment_m: float = 10.0
  # Test-time mirror averaging (not in the paper; DESIGN.md deviation 19): every pair is also
  # predicted left-right flipped (images, K, cam_to_ego) and the two estimates are averaged, so
  # the prediction is exactly mirror-equivariant. Used by evaluation, the periodic and learning
  # evaluations and `experiments.predict`; twice the inference cost. False: the paper's.
  mirror_average: bool = False


@dataclasses.dataclass(frozen=True)
class Config:
  name: str = "paper"
  data: DataConfig = DataConfig()
  model: ModelConfig = ModelConfig()
  loss: LossConfig = LossConfig()
  train: TrainConfig = TrainConfig()
  mesh: MeshConfig = MeshConfig()
  eval: EvalConfig = EvalConfig()


# ---------------------------------------------------------------------------------------------
# Dict round trip and overrides.


def to_dict(cfg: Any) -> dict[str, Any]:
  """Nested plain dict (tuples become lists), JSON-serialisable."""
  return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _field_types(cls: type) -> dict[str, Any]:
  return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, where: str) -> Any:
  """Converts `value` (from JSON or a command-line string) to the field type `tp`."""
  origin = typing.get_origin(tp)
  if dataclasses.is_dataclass(tp):
    if not isinstance(value, dict):
      raise ValueError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
    return from_dict(tp, value, where)
  if origin is tuple:
    args = typing.get_args(tp)
    if isinstance(value, str):
      value = [v.strip() for v in value.split(",") if v.strip()] if value.strip() else []
    if not isinstance(value, (list, tuple)):
      raise ValueError(f"{where}: expected a comma-separated list, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
      return tuple(_coerce(v, args[0], where) for v in value)
    if len(value) != len(args):
      raise ValueError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
    return tuple(_coerce(v, a, where) for v, a in zip(value, args))
  if origin in (types.UnionType, typing.Union):
    raise TypeError(f"{where}: union types are not supported in configs")
  if tp is bool:
    if isinstance(value, bool):
      return value
    if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
      return True
    if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
      return False
    raise ValueError(f"{where}: expected true/false, got {value!r}")
  if tp is int:
    if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
      raise ValueError(f"{where}: expected an integer, got {value!r}")
    try:
      return int(float(value)) if isinstance(value, str) and "e" in value.lower() else int(value)
    except (TypeError, ValueError):
      raise ValueError(f"{where}: expected an integer, got {value!r}") from None
  if tp is float:
    try:
      return float(value)
    except (TypeError, ValueError):
      raise ValueError(f"{where}: expected a number, got {value!r}") from None
  if tp is str:
    return str(value)
  raise TypeError(f"{where}: unsupported field type {tp!r}")


def from_dict(cls: type, data: dict[str, Any], where: str = "config") -> Any:
  """Builds dataclass `cls` from a nested dict; unknown keys are an error."""
  hints = _field_types(cls)
  unknown = set(data) - set(hints)
  if unknown:
    raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(hints)}")
  kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
  return cls(**kwargs)


# Alternative spellings of keys: the loss options are also reachable as `train.loss.<key>`.
KEY_ALIASES = {"train.loss.": "loss."}


def replace(cfg: Any, key: str, value: Any) -> Any:
  """Returns `cfg` with the dotted `key` set to `value` (coerced to the field's type)."""
  if isinstance(cfg, Config):
    for alias, target in KEY_ALIASES.items():
      if key.startswith(alias):
        key = target + key[len(alias):]
  head, _, rest = key.partition(".")
  hints = _field_types(type(cfg))
  if head not in hints:
    raise ValueError(f"unknown config key {key!r}: {type(cfg).__name__} has {sorted(hints)}")
  if rest:
    sub = getattr(cfg, head)
    if not dataclasses.is_dataclass(sub):
      raise ValueError(f"unknown config key {key!r}: {head!r} is a leaf")
    return dataclasses.replace(cfg, **{head: replace(sub, rest, value)})
  if dataclasses.is_dataclass(hints[head]):
    raise ValueError(f"config key {key!r} names a section; set one of its fields")
  return dataclasses.replace(cfg, **{head: _coerce(value, hints[head], key)})


def apply_overrides(cfg: Config, overrides: list[str] | tuple[str, ...]) -> Config:
  """Applies `["train.steps=100", "data.test_sequences=09,10"]`; unknown keys fail."""
  for item in overrides:
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
      raise ValueError(f"override {item!r} is not of the form key=value")
    cfg = replace(cfg, key.strip(), value.strip())
  return cfg


def config_hash(cfg: Any) -> str:
  return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True).encode()).hexdigest()[:16]


def eval_frame_step(data: DataConfig, sequence: str) -> int:
  """The evaluation frame step of `sequence` (per-sequence overrides, else the default)."""
  for item in data.eval_frame_step_overrides:
    seq, sep, step = item.partition(":")
    if not sep:
      raise ValueError(f"data.eval_frame_step_overrides: {item!r} is not SEQ:STEP")
    if seq.strip() == sequence:
      return int(step)
  return data.eval_frame_step
