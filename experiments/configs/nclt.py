"""Presets for `python -m experiments.nclt --config NAME` (facts: docs/datasets.md, "NCLT").

Each preset is the KITTI preset of the same name (experiments/configs/kitti.py) with NCLT's data
settings: sessions (train 2012-01-08, 2012-02-04, 2013-04-05; test 2012-03-17; staged names use
'_'), the authors' 224 x 384 (H x W) network input of the upright Cam 5 crop, 0-2 m training
pairs with translations bounded by 3 m, test pairs every 5th frame, large-rotation pairs drawn with
p = 0.7. The BEV grid (128 x 128 at 0.8 m, crop 32 x 64 ahead of the camera), D bins and the 7 x 7
correlation are the paper's, shared by all three datasets.

- `paper` (+ the ablations `paper-crop24`, `paper-crop16`, `paper-bev256`, `paper-corr9`).
- `smoke`: KITTI's smoke network on the synthetic NCLT world (`python -m data_prep.synthetic
  --layout nclt`: sequence 00 = 2012-01-08 trains, 10 = 2012-03-17 tests); tests and quick checks.
"""

from __future__ import annotations

import dataclasses

from bevodom_jax import config as config_lib
from experiments.configs import kitti as kitti_presets

PRESETS = ("paper", "paper-crop24", "paper-crop16", "paper-bev256", "paper-corr9", "smoke")
DEFAULT = "paper"
TRAIN = ("2012_01_08", "2012_02_04", "2013_04_05")
TEST = ("2012_03_17",)


def _r(obj, **kw):
  return dataclasses.replace(obj, **kw)


def get_config(name: str = DEFAULT) -> config_lib.Config:
  if name not in PRESETS:
    raise ValueError(f"unknown config {name!r}; presets: {', '.join(PRESETS)}")
  cfg = kitti_presets.get_config(name)
  m = cfg.model
  if name == "smoke":
    data = _r(cfg.data, train_sequences=("2012_01_08",), test_sequences=TEST,
              pair_max_dist_m=2.0, eval_frame_step=1, eval_frame_step_overrides=())
    return _r(cfg, name="nclt-smoke", data=data,
              model=_r(m, decoder=_r(m.decoder, max_dist_m=3.0)))
  data = _r(cfg.data, image_hw=(224, 384), train_sequences=TRAIN, test_sequences=TEST,
            pair_max_dist_m=2.0, rotation_prob=0.7, eval_frame_step=5,
            eval_frame_step_overrides=())
  return _r(cfg, name=f"nclt-{name}", data=data, model=_r(m, decoder=_r(m.decoder, max_dist_m=3.0)))
