"""Presets for `python -m experiments.kitti --config NAME`.

`get_config(name)` returns a frozen `Config`; each variant edits the paper base in a few visible
lines. Names:

- `paper`: the paper's KITTI setup (ResNet-50, 384 x 1216, D = 112 over 2-58 m, C_B = 80,
  128 x 128 BEV at 0.8 m cropped to 32 x 64, 7 x 7 correlation). For GPU/TPU.
- `paper-crop24`, `paper-crop16`: ablation crops 24 x 64 and 16 x 64 (rows nearest the ego).
- `paper-bev256`: ablation 256 x 256 at 0.2 m (x, y in [-25.6, 25.6)), D = 112 over 2-30 m.
- `paper-corr9`: ablation 9 x 9 correlation.
- `cpu`: the CPU default (the no-argument run), sized for a 2-core machine, <= 20 minutes.
- `cpu-long`: the longer CPU run (<= 90 minutes) that is meant to meet the accuracy bar.
- `smoke`: tiny, for tests and quick checks (well under 2 minutes end to end).
"""

from __future__ import annotations

import dataclasses

from bevodom_jax import config as config_lib

PRESETS = ("cpu", "cpu-long", "cpu-resnet", "smoke", "paper", "paper-crop24", "paper-crop16",
           "paper-bev256", "paper-corr9")
DEFAULT = "cpu"


def _r(obj, **kw):
  return dataclasses.replace(obj, **kw)


def paper() -> config_lib.Config:
  return config_lib.Config(name="paper")


def _cpu_model(m: config_lib.ModelConfig) -> config_lib.ModelConfig:
  """A small network that learns fast per CPU-second (see README, "Presets")."""
  return _r(
      m,
      encoder=_r(m.encoder, backbone="resnet18", base_width=16, fpn_channels=32, output_stride=8,
                 depth_net_channels=64, num_depth_blocks=1, use_aspp=False, dcn="grouped"),
      # 0.8 m bins = one BEV cell (1 m bins left every 5th BEV row empty); ground depth prior:
      # from scratch the depth softmax starts flat (DESIGN.md, "Learning on CPU").
      lss=_r(m.lss, depth_min_m=2.0, depth_max_m=34.0, depth_step_m=0.8, context_channels=32,
             depth_prior="ground"),
      decoder=_r(m.decoder, conv_channels=(32, 16, 8), mlp_width=256, head_width=64),
  )


def _compact_model(m: config_lib.ModelConfig) -> config_lib.ModelConfig:
  """The CPU network: compact stride-8 encoder, GroupNorm, the whole 48 x 64 BEV ahead."""
  return _r(
      m, norm="group",
      # Four lifted rows per stride-8 feature row (2 px apart: a 1 m step moves the road by more
      # than a lifted row); their context starts as the cell means of a fixed band-pass of the
      # image under a zero-initialised head, so the correlation follows the motion at init
      # (DESIGN.md, "Learning on CPU", fourth round; `experiments.matchability --model`).
      encoder=_r(m.encoder, backbone="compact", base_width=32, output_stride=8, lift_rows=4,
                 fine_highpass_sigma=3.0, zero_init_head=True),
      # 0.8 m bins = one BEV cell (coarser bins leave BEV rows empty); 48 rows = 38.4 m ahead.
      # Ground depth prior: road pixels start at their ground-plane depth, so the BEV holds the
      # road texture where it lies from step 0 and the flow loss has something to match.
      lss=_r(m.lss, depth_min_m=2.0, depth_max_m=40.4, depth_step_m=0.8, context_channels=32,
             crop_x0=64, crop_y0=32, crop_shape=(48, 64), depth_prior="ground"),
      # Centred, L2-normalised cells: a cosine correlation that does not peak at zero shift.
      # The "slice" form: at these shapes (8 pairs, 54 x 70 x 32 with the halo) its forward +
      # backward on XLA:CPU took 0.6-0.9 x the "banded" form's ("banded" is faster at the
      # paper's 80 channels), the train step 1.06-1.10 x (DESIGN.md "Benchmarks and kernel
      # defaults").
      correlation=_r(m.correlation, bev_conv_channels=32, feature_norm="centre_l2", impl="slice"),
      decoder=_r(m.decoder, conv_channels=(64, 64, 128, 128), conv_strides=(1, 2, 2, 2),
                 input_batchnorm=False, mlp_width=256, head_width=64,
                 # Near the identity (first yaws within ~13 deg) with a head that still gets
                 # gradient: at 1e-4 it learnt one turn direction only (DESIGN.md, fifth round).
                 identity_rotation_init=True, rotation_kernel_scale=0.1),
  )


def _cpu_data(d: config_lib.DataConfig) -> config_lib.DataConfig:
  # The synthetic test drives reach 14.6 m/s: every 2nd frame keeps each eval step within the
  # 0-3 m training band (83-86 % of them within the 7 x 7 correlation's +-2.4 m; KITTI: 09:2,
  # 10:3).
  # Forward pairs only (the test direction): the sign of the motion need not be learned.
  # Half the pairs mirrored left-right: drives turn one way more often than the other (the
  # default world's training drives turn left 3 x as often as right), and without it the
  # network learnt the rarer direction's turns as straight (DESIGN.md, deviation 18).
  return _r(d, image_hw=(96, 320), synthetic_frames=0, rotation_min_deg=5.0,
            eval_frame_step_overrides=("09:2", "10:2"), pair_direction="forward",
            mirror_prob=0.5)


def _cpu_train(t: config_lib.TrainConfig, steps: int, eval_every: int) -> config_lib.TrainConfig:
  # EMA of the weights for evaluation: held-out error jumped by up to 0.3 m between evaluations
  # of the raw weights (docs/learning/README.md, fourth round). The rate decays to 0.1 x by the
  # last step (the schedule follows the run's length): the default run's yaw error halved
  # against the former 0.5 x per 3,000 steps, and `cpu-long` went from RTE 5.6 / 6.1 % to
  # 2.2 / 4.2 % (docs/learning/README.md, sixth and seventh rounds).
  return _r(t, steps=steps, batch_size=8, learning_rate=1e-3, warmup_steps=100,
            grad_clip_norm=1.0, checkpoint_every=200, log_every=25, eval_every=eval_every,
            ema_decay=0.99, lr_decay=0.1, lr_decay_steps=steps)


def _cpu_eval(e: config_lib.EvalConfig) -> config_lib.EvalConfig:
  # Each pair also predicted mirrored and the two averaged: after 1,000 steps the network read
  # one turn direction at ~60 % of its angle and the other fully, on the original and on the
  # flipped images alike; the average is exactly mirror-equivariant (DESIGN.md, deviation 19).
  return _r(e, mirror_average=True)


def get_config(name: str = DEFAULT) -> config_lib.Config:
  base = paper()
  m = base.model
  if name == "paper":
    return base
  if name == "paper-crop24":
    return _r(base, name=name, model=_r(m, lss=_r(m.lss, crop_x0=64, crop_shape=(24, 64))))
  if name == "paper-crop16":
    return _r(base, name=name, model=_r(m, lss=_r(m.lss, crop_x0=64, crop_shape=(16, 64))))
  if name == "paper-bev256":
    lss = _r(m.lss, grid_min_m=(-25.6, -25.6), cell_m=0.2, grid_shape=(256, 256), depth_max_m=30.0,
             depth_step_m=0.25, crop_x0=128, crop_y0=64, crop_shape=(128, 128))
    return _r(base, name=name, model=_r(m, lss=lss))
  if name == "paper-corr9":
    return _r(base, name=name, model=_r(m, correlation=_r(m.correlation, max_shift=4)))
  if name in ("cpu", "cpu-long"):
    # Turn oversampling: frames with a 5-45 deg partner draw 2 more pairs an epoch (DESIGN.md,
    # deviation 21): RTE 12.9 / 30.4 -> 7.1 / 7.5 % on the default world, 22.7 / 14.0 -> 12.4
    # / 8.5 % on the suburb one, D_scale unchanged (docs/learning/README.md, ninth round).
    data = _r(_cpu_data(base.data), rotation_repeat=2)
    if name == "cpu-long":
      # The network input from just above the horizon (the KITTI rig's is at 0.49 of the
      # height): 1.67 x the pixel rows on the road for the same input size and step. With turn
      # oversampling, per-pair 0.129 / 0.118 -> 0.120 / 0.104 m, RTE 3.14 / 5.04 -> 2.33 /
      # 3.95 %, D_scale 0.078 / 0.072 -> 0.077 / 0.060 (docs/learning/README.md, twelfth round).
      # `cpu` (1,000 steps) is not measured with it.
      data = _r(data, image_rows=(0.4, 1.0))
    # Refinement (DESIGN.md deviation 23): frame t+1's BEV resampled under the first estimate,
    # correlated again, a second decoder reads the residual. `cpu-long`: per-pair 0.120 / 0.104
    # -> 0.085 / 0.075 m, RTE 1.28 / 3.09 %, D_scale 0.077 / 0.060 -> 0.049 / 0.039 (twelfth
    # round). `cpu`, 1.22 x the step: D_scale 0.125 / 0.125 -> 0.082 / 0.089 on the default
    # world, lower on the suburb and industrial worlds too (docs/learning/README.md, thirteenth
    # and fourteenth rounds).
    model = _compact_model(m)
    model = _r(model, decoder=_r(model.decoder, refine=True))
    # Dense supervision of the correlation from the GT pose (DESIGN.md, "Learning on CPU").
    return _r(base, name=name, data=data, model=model,
              loss=_r(base.loss, flow_weight=1.0),
              train=_cpu_train(base.train, 1000 if name == "cpu" else 4800,
                               400 if name == "cpu" else 1000),
              eval=_cpu_eval(base.eval))
  if name == "cpu-resnet":  # the paper's network family shrunk for the CPU (the former `cpu`)
    return _r(base, name=name, data=_cpu_data(base.data), model=_cpu_model(m),
              train=_cpu_train(base.train, 1000, 400), eval=_cpu_eval(base.eval))
  if name == "smoke":
    mm = _cpu_model(m)
    mm = _r(mm, encoder=_r(mm.encoder, base_width=8, fpn_channels=8, depth_net_channels=16),
            lss=_r(mm.lss, depth_max_m=18.0, depth_step_m=2.0, context_channels=8,
                   crop_shape=(16, 32), crop_y0=48),
            decoder=_r(mm.decoder, conv_channels=(8, 8, 4), mlp_width=32, head_width=16))
    return _r(
        base, name=name,
        data=_r(base.data, image_hw=(64, 192), train_sequences=("00",), test_sequences=("09",),
                synthetic_frames=200, synthetic_root="runs/cache/synthetic-smoke",
                eval_frame_step_overrides=(), eval_frame_step=1, shuffle_buffer=64),
        model=mm,
        train=_r(base.train, steps=20, batch_size=4, learning_rate=1e-3, checkpoint_every=10,
                 log_every=5),
        eval=_r(base.eval, batch_size=4),
    )
  raise ValueError(f"unknown config {name!r}; presets: {', '.join(PRESETS)}")
