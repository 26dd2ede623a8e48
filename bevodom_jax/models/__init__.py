"""Stage 2, the model: learned parts of BEV-ODOM (Flax Linen) and `build_model(model_cfg)`.

Modules, in reading order: `resnet` (the ResNet backbone), `fpn` (SECOND-FPN neck), `depth_net`
(depth distribution and context, camera-aware, deformable conv), `compact` (the small CPU
encoder in place of the three; `efficientnet_lite`, its ImageNet-initialisable trunk option),
`pose_decoder` (the MLP head), `flow_fit` (the parameter-free
read-out), `bevodom` (`BEVOdom`: the wiring of the stages, with `bevodom_jax.lss` and
`bevodom_jax.correlation`).
"""

from __future__ import annotations

from bevodom_jax import config as config_lib
from bevodom_jax.models.bevodom import (STAGES, BEVEncoder, BEVOdom, ImageEncoder, compute_dtype,
                                        correlate_pairs, stage_variables)
from bevodom_jax.models.depth_net import (ASPP, CameraSE, DeformableConv, DepthNet, camera_vector,
                                          deform_conv)
from bevodom_jax.models.fpn import SecondFPN
from bevodom_jax.models.pose_decoder import (FlowHead, PoseDecoder, pose_matrix,
                                             postprocess_heads)
from bevodom_jax.models.resnet import BasicBlock, Bottleneck, ResNet, stage_channels


def build_model(model_cfg: config_lib.ModelConfig, *, bn_axis_name: str | None = None) -> BEVOdom:
  """The BEV-ODOM module for `model_cfg` (see `BEVOdom` for the call signature).

  `bn_axis_name`: passed to every BatchNorm (`axis_name`); "data" for the shard_map train step.
  """
  if not isinstance(model_cfg, config_lib.ModelConfig):
    raise TypeError(f"build_model: expected a ModelConfig (cfg.model), got {type(model_cfg)}")
  compute_dtype(model_cfg.dtype)  # validate early
  return BEVOdom(model_cfg, bn_axis_name=bn_axis_name)


__all__ = [
    "ASPP", "BEVEncoder", "BEVOdom", "BasicBlock", "Bottleneck", "CameraSE", "DeformableConv",
    "DepthNet", "FlowHead", "ImageEncoder", "PoseDecoder", "ResNet", "STAGES", "SecondFPN",
    "build_model", "camera_vector", "compute_dtype", "correlate_pairs", "deform_conv",
    "pose_matrix", "postprocess_heads", "stage_channels", "stage_variables",
]
