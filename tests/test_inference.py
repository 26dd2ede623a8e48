"""`bevodom_jax.eval.inference.load_state`: what the user can get wrong raises
`CheckpointLoadError`."""

import os

import pytest

from bevodom_jax.eval import inference
from experiments.configs import kitti as presets


def test_missing_folder_names_the_folder(tmp_path):
  missing = tmp_path / "nope"
  with pytest.raises(inference.CheckpointLoadError, match="no such folder") as info:
    inference.load_state(presets.get_config("smoke"), str(missing))
  assert isinstance(info.value, ValueError)
  assert str(missing) in str(info.value) and str(info.value).startswith("--checkpoint ")


def test_folder_without_checkpoint_names_the_folder(tmp_path):
  empty = tmp_path / "checkpoints"
  empty.mkdir()
  with pytest.raises(inference.CheckpointLoadError, match="holds no checkpoint") as info:
    inference.load_state(presets.get_config("smoke"), str(empty))
  assert os.path.abspath(empty) in str(info.value)
