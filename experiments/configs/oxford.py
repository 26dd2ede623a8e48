"""Presets for `python -m experiments.oxford --config NAME` (facts: docs/datasets.md, "Oxford").

Each preset is the KITTI preset of the same name (experiments/configs/kitti.py) with Oxford's data
settings: sessions (train 2019-01-11-13-24-51, 2019-01-14-14-15-12, 2019-01-15-14-24-38; test
2019-01-15-13-06-37; staged names use '_'), the authors' 320 x 640 (H x W) network input, taken
from the middle half of the rows of the 1024 x 1024 ``mono_rear`` frame (our choice: the
authors' rectified crop is not published), 0-3 m training pairs with translations bounded by 4 m,
test pairs every 5th frame, large-rotation pairs drawn with p = 0.7. BEV grid, D bins and the
7 x 7 correlation are the paper's. The ego frame is attached to the rear camera
(data_prep/converted.py), so the usual crop "ahead of the camera" is the paper's crop behind the
vehicle.

- `paper` (+ the ablations `paper-crop24`, `paper-crop16`, `paper-bev256`, `paper-corr9`).
- `smoke`: KITTI's smoke network on the synthetic Oxford world (`python -m data_prep.synthetic
  --layout oxford`: sequence 00 = 2019-01-11-13-24-51 trains, 10 = 2019-01-15-13-06-37 tests).
"""

from __future__ import annotations

import dataclasses

from bevodom_jax import config as config_lib
from experiments.configs import kitti as kitti_presets

PRESETS = ("paper", "paper-crop24", "paper-crop16", "paper-bev256", "paper-corr9", "smoke")
DEFAULT = "paper"
TRAIN = ("2019_01_11_13_24_51", "2019_01_14_14_15_12", "2019_01_15_14_24_38")
TEST = ("2019_01_15_13_06_37",)


def _r(obj, **kw):
  return dataclasses.replace(obj, **kw)


def get_config(name: str = DEFAULT) -> config_lib.Config:
  if name not in PRESETS:
    raise ValueError(f"unknown config {name!r}; presets: {', '.join(PRESETS)}")
  cfg = kitti_presets.get_config(name)
  m = cfg.model
  if name == "smoke":
    data = _r(cfg.data, train_sequences=("2019_01_11_13_24_51",), test_sequences=TEST,
              pair_max_dist_m=3.0, eval_frame_step=1, eval_frame_step_overrides=())
    return _r(cfg, name="oxford-smoke", data=data)
  data = _r(cfg.data, image_hw=(320, 640), image_rows=(0.25, 0.75), train_sequences=TRAIN,
            test_sequences=TEST, pair_max_dist_m=3.0, rotation_prob=0.7, eval_frame_step=5,
            eval_frame_step_overrides=())
  return _r(cfg, name=f"oxford-{name}", data=data,
            model=_r(m, decoder=_r(m.decoder, max_dist_m=4.0)))
