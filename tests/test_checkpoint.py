"""Checkpoints: layout, restore into another mesh (8 -> 1 and 1 -> 8 devices), damaged-latest
fallback, and a clear error when the checkpoint does not fit the model."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

import _train_testlib as lib
from bevodom_jax import config as config_lib
from bevodom_jax.train import checkpoint, sharding, step as train_lib

CFG = lib.test_config()
CONFIG_DICT = config_lib.to_dict(CFG)
fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)


@pytest.fixture(scope="module")
def host_state():
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=8))
  state = lib.host_tree(train_lib.create_train_state(CFG, mesh,
                                                    train_lib.init_rngs(CFG.train.seed)[0]))
  # Make every leaf distinctive (not just the init): step 7, params shifted by a ramp.
  ramp = iter(range(1, 10_000))
  params = jax.tree.map(lambda x: (x + 1e-3 * next(ramp)).astype(x.dtype), state.params)
  return state.replace(step=np.int32(7), params=params)


def _mesh(n):
  return sharding.make_mesh(config_lib.MeshConfig(num_devices=n))


def _save(directory, step, host_state, mesh, keep=3):
  ckpt = checkpoint.Checkpointer(directory, save_every=1, keep=keep)
  state = jax.device_put(host_state.replace(step=np.int32(step)), sharding.replicated(mesh))
  assert ckpt.save(step, state, CONFIG_DICT, {"data_manifest_hash": "abc"})
  ckpt.close()


def _restore(directory, cfg, mesh):
  ckpt = checkpoint.Checkpointer(directory, save_every=1, keep=3)
  try:
    return ckpt.restore_latest(train_lib.abstract_train_state(cfg, mesh), config_lib.to_dict(cfg))
  finally:
    ckpt.close()


def test_layout_and_restore_8_to_1_to_8_devices(tmp_path, host_state):
  _save(tmp_path / "a", 7, host_state, _mesh(8))
  assert {"config", "meta", "state"} <= set(os.listdir(tmp_path / "a" / "7"))
  one = _mesh(1)
  restored = _restore(tmp_path / "a", CFG, one)
  assert restored.step == 7 and restored.skipped == []
  assert restored.config == CONFIG_DICT
  assert restored.meta["data_manifest_hash"] == "abc" and restored.meta["step"] == 7
  for leaf in jax.tree.leaves(restored.state):
    assert leaf.sharding.mesh.devices.size == 1 and leaf.sharding.is_fully_replicated
  lib.assert_trees_equal(lib.host_tree(restored.state), host_state, "8 -> 1 devices")

  # ... and back: saved from the 1-device mesh, restored on 8.
  ckpt = checkpoint.Checkpointer(tmp_path / "b", save_every=1, keep=3)
  ckpt.save(7, restored.state, CONFIG_DICT, {})
  ckpt.close()
  again = _restore(tmp_path / "b", CFG, _mesh(8))
  for leaf in jax.tree.leaves(again.state):
    assert leaf.sharding.mesh.devices.size == 8 and leaf.sharding.is_fully_replicated
  lib.assert_trees_equal(lib.host_tree(again.state), host_state, "1 -> 8 devices")


def _largest_file(directory):
  files = [os.path.join(root, name) for root, _, names in os.walk(directory) for name in names]
  return max(files, key=os.path.getsize)


# orbax reports the failed reads of a damaged checkpoint from its async workers as well.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["truncate", "flip_bytes", "delete_meta"])
def test_damaged_latest_falls_back_to_previous(tmp_path, host_state, damage):
  mesh = _mesh(8)
  directory = tmp_path / "ckpt"
  _save(directory, 1, host_state, mesh)
  _save(directory, 2, host_state.replace(
      params=jax.tree.map(lambda x: x + np.float32(1), host_state.params)), mesh)
  if damage == "delete_meta":  # a half-written step: the meta item never arrived
    os.remove(os.path.join(directory, "2", "meta", "metadata"))
  else:
    target = _largest_file(directory / "2" / "state")
    size = os.path.getsize(target)
    with open(target, "r+b") as f:
      if damage == "truncate":
        f.truncate(size // 2)
      else:  # the file still decodes (or not): the checksum in meta catches it
        f.seek(size // 2)
        chunk = f.read(16)
        f.seek(size // 2)
        f.write(bytes(b ^ 0x5A for b in chunk))
  with pytest.warns(RuntimeWarning, match=r"checkpoint .*/2 is damaged or incomplete"):
    restored = _restore(directory, CFG, mesh)
  assert restored.step == 1 and restored.skipped == [2]
  lib.assert_trees_equal(lib.host_tree(restored.state), host_state.replace(step=np.int32(1)),
                         "fallback checkpoint")


def test_restore_step_exact_and_damaged(tmp_path, host_state):
  mesh = _mesh(8)
  directory = tmp_path / "ckpt"
  _save(directory, 1, host_state, mesh)
  _save(directory, 2, host_state, mesh)
  os.remove(os.path.join(directory, "2", "meta", "metadata"))
  ckpt = checkpoint.Checkpointer(directory, save_every=1, keep=3)
  abstract = train_lib.abstract_train_state(CFG, mesh)
  assert ckpt.restore_step(1, abstract, CONFIG_DICT).step == 1
  with pytest.raises(checkpoint.CheckpointDamagedError, match="/2 is damaged"):
    ckpt.restore_step(2, abstract, CONFIG_DICT)
  with pytest.raises(checkpoint.CheckpointDamagedError, match="no checkpoint for step 5"):
    ckpt.restore_step(5, abstract, CONFIG_DICT)
  ckpt.close()


def test_all_damaged_is_an_error(tmp_path, host_state):
  directory = tmp_path / "ckpt"
  _save(directory, 3, host_state, _mesh(8))
  os.remove(os.path.join(directory, "3", "meta", "metadata"))
  with pytest.warns(RuntimeWarning), pytest.raises(checkpoint.CheckpointDamagedError,
                                                   match="no readable checkpoint"):
    _restore(directory, CFG, _mesh(8))


def test_checkpoint_of_another_model_is_a_clear_error(tmp_path, host_state):
  _save(tmp_path / "c", 4, host_state, _mesh(8))
  other = lib.test_config("model.decoder.mlp_width=32", "model.lss.context_channels=16")
  with pytest.raises(checkpoint.CheckpointMismatchError) as info:
    _restore(tmp_path / "c", other, _mesh(8))
  message = str(info.value)
  assert "does not fit the model" in message
  assert "params.decoder.fc1.kernel" in message or "decoder" in message
  assert "model.decoder.mlp_width: 16 -> 32" in message
  assert "model.lss.context_channels: 8 -> 16" in message


def test_checksum_sees_every_bit():
  a = {"x": np.zeros((3, 4), np.float32), "y": np.arange(5, dtype=np.int32)}
  base = checkpoint.state_checksum(a)
  flipped = {"x": a["x"].copy(), "y": a["y"]}
  flipped["x"].view(np.uint32)[2, 1] ^= 1 << 31  # -0.0: equal as floats, different bits
  assert checkpoint.state_checksum(flipped) != base
  swapped = {"x": a["x"], "y": a["y"][::-1].copy()}  # same multiset of values, other order
  assert checkpoint.state_checksum(swapped) != base
