import pytest

from bevodom_jax import config as config_lib
from experiments.configs import kitti as presets


def test_presets_build_and_roundtrip():
  for name in presets.PRESETS:
    cfg = presets.get_config(name)
    again = config_lib.from_dict(config_lib.Config, config_lib.to_dict(cfg))
    assert again == cfg, name
    hash(cfg)  # frozen: usable as a static jit argument


def test_overrides_typed_and_strict():
  cfg = config_lib.apply_overrides(presets.get_config("smoke"), [
      "train.steps=7", "train.batch_size=16", "train.learning_rate=3e-4",
      "data.test_sequences=09,10", "model.correlation.halo=false", "data.image_hw=64,128"])
  assert cfg.train.steps == 7 and cfg.train.batch_size == 16
  assert cfg.train.learning_rate == pytest.approx(3e-4)
  assert cfg.data.test_sequences == ("09", "10")
  assert cfg.model.correlation.halo is False
  assert cfg.data.image_hw == (64, 128)
  with pytest.raises(ValueError, match="unknown config key"):
    config_lib.apply_overrides(cfg, ["train.stepz=3"])
  with pytest.raises(ValueError, match="integer"):
    config_lib.apply_overrides(cfg, ["train.steps=abc"])
  with pytest.raises(ValueError, match="key=value"):
    config_lib.apply_overrides(cfg, ["train.steps"])


def test_paper_preset_values():
  cfg = presets.get_config("paper")
  assert cfg.model.lss.num_depth_bins == 112
  assert cfg.model.lss.grid_shape == (128, 128) and cfg.model.lss.crop_shape == (32, 64)
  assert cfg.data.image_hw == (384, 1216)
  assert config_lib.eval_frame_step(cfg.data, "10") == 3
  assert config_lib.eval_frame_step(cfg.data, "09") == 2


@pytest.mark.slow
def test_import_does_not_pull_tensorflow():
  import subprocess
  import sys
  code = ("import sys, bevodom_jax, bevodom_jax.config; "
          "import importlib, pkgutil\n"
          "for m in pkgutil.walk_packages(bevodom_jax.__path__, 'bevodom_jax.'):\n"
          "  if m.name != 'bevodom_jax.data.input_pipeline': importlib.import_module(m.name)\n"
          "assert 'tensorflow' not in sys.modules, 'tensorflow imported'")
  subprocess.run([sys.executable, "-c", code], check=True)


def test_named_learning_variants_apply_to_the_cpu_preset():
  """Every named variant of experiments.learning names real config keys with valid values."""
  from experiments import learning
  for name, overrides in learning.VARIANTS.items():
    cfg = config_lib.apply_overrides(presets.get_config("cpu"), list(overrides))
    assert cfg.name == "cpu", name
