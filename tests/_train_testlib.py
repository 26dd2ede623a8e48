"""Shared pieces of the training-at-scale tests (test_train / sharding / checkpoint / resume /
multihost): one small config of the REAL model, deterministic host batches keyed by data position,
and the settings that keep CPU compiles short (`fast_compiles_fixture`, the one fast-compile fixture
of the suite, also used by test_models / test_benchmark). Also imported by the subprocess scripts.

Every test that compiles a step uses `test_config()` unchanged (or with train.* overrides only),
so the whole set shares one compiled 8-device step.
"""

from __future__ import annotations

import os
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The smoke preset, shrunk where it costs compile time but not the structure (ResNet-18 + FPN +
# DepthNet + LSS + halo correlation + BN decoder); dropout off so that device layouts agree.
TEST_OVERRIDES = (
    "data.image_hw=64,192",
    "train.batch_size=8",
    "train.steps=6",
    "train.checkpoint_every=3",
    "train.log_every=2",
    "model.encoder.aspp_dropout=0",
    "model.encoder.use_camera_se=false",
    "model.decoder.conv_channels=4",
    "model.decoder.conv_strides=2",
    "model.decoder.mlp_width=16",
    # The ground depth prior makes 2-process and 1-process runs differ by 1e-5..4e-4 relative
    # after 2 steps, 20x the row-permutation noise the multi-host test allows (DESIGN.md,
    # "Training at scale"); these tests check the distribution machinery, so they run without it.
    "model.lss.depth_prior=none",
)

# KITTI 00 P2 intrinsics resized from 1241 x 376 to 192 x 64 (DESIGN.md pixel convention).
_SX, _SY = 192 / 1241, 64 / 376
K_TEST = np.array([[718.856 * _SX, 0.0, (607.1928 + 0.5) * _SX - 0.5],
                   [0.0, 718.856 * _SY, (185.2157 + 0.5) * _SY - 0.5],
                   [0.0, 0.0, 1.0]], np.float32)
CAM_TO_EGO = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float32)

# Env for subprocesses: same XLA flags and compile settings as this process (bitwise programs).
FAST_COMPILE_ENV = {"JAX_DISABLE_MOST_OPTIMIZATIONS": "true"}


def test_config(*extra: str):
  from bevodom_jax import config as config_lib
  from experiments.configs import kitti

  return config_lib.apply_overrides(kitti.get_config("smoke"), list(TEST_OVERRIDES) + list(extra))


def synthetic_batch(cfg, position: int, *, process_index: int = 0, process_count: int = 1,
                    nan: bool = False) -> dict[str, np.ndarray]:
  """The global batch at data position `position` (a pure function of it), or this process's
  rows `[p * B / P, (p + 1) * B / P)` of it."""
  batch = cfg.train.batch_size
  height, width = cfg.data.image_hw
  rng = np.random.default_rng(1000 + position)
  out = {
      "images": rng.normal(size=(batch, 2, height, width, 3)).astype(np.float32),
      "K": np.broadcast_to(K_TEST, (batch, 3, 3)).copy(),
      "cam_to_ego": np.broadcast_to(CAM_TO_EGO, (batch, 4, 4)).copy(),
      "rel_3dof": np.concatenate([rng.uniform(0.0, 2.0, (batch, 1)),
                                  rng.uniform(-0.2, 0.2, (batch, 1)),
                                  rng.uniform(-0.3, 0.3, (batch, 1))], 1).astype(np.float32),
  }
  if nan:
    out["images"][0, 0, 0, 0, 0] = np.nan
  local = batch // process_count
  return {k: v[process_index * local:(process_index + 1) * local] for k, v in out.items()}


def batch_factory(cfg, *, process_index: int = 0, process_count: int = 1, nan_at: int = -1,
                  block_at: int = -1, block_marker: str = "", calls: list | None = None):
  """`factory(start_step)` for `train_and_evaluate`: batches by data position from `start_step`.

  `block_at`: asking for that position blocks forever (a run to be killed from outside), after
  creating the file `block_marker`.
  """

  def factory(start_step: int):
    if calls is not None:
      calls.append(start_step)
    position = start_step
    while True:
      if position == block_at:
        if block_marker:
          with open(block_marker, "w") as f:
            f.write(str(position))
        while True:
          time.sleep(3600)
      yield synthetic_batch(cfg, position, process_index=process_index,
                            process_count=process_count, nan=position == nan_at)
      position += 1

  return factory


def subprocess_env(**extra: str) -> dict[str, str]:
  env = dict(os.environ)
  env.update(FAST_COMPILE_ENV)
  env["PYTHONPATH"] = os.pathsep.join([ROOT, os.path.join(ROOT, "tests")] +
                                      ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
  env.update(extra)
  return env


def host_tree(tree):
  import jax

  with jax.transfer_guard("allow"):
    return jax.tree.map(np.asarray, jax.device_get(tree))


def train_steps(cfg, mesh, state, count: int) -> list:
  """Runs `count` train steps of 1-device batches `synthetic_batch(cfg, 0..count - 1)` from
  `state` (donated); checks each step's metrics are finite; returns the state after each, as NumPy."""
  from bevodom_jax.train import sharding, step as train_lib

  step = train_lib.make_train_step(cfg, mesh)
  rng = sharding.put_replicated(train_lib.init_rngs(0)[1], mesh)
  seen = []
  for position in range(count):
    batch = sharding.host_to_global(synthetic_batch(cfg, position), mesh, 1)
    state, metrics = step(state, batch, rng)
    assert bool(metrics["finite"])
    seen.append(host_tree(state))
  return seen


def restore_final(workdir: str, cfg, mesh):
  """The newest checkpoint's state of a finished run, as NumPy."""
  from bevodom_jax.train import checkpoint, step as train_lib

  ckpt = checkpoint.Checkpointer(os.path.join(workdir, "checkpoints"), save_every=1, keep=10)
  restored = ckpt.restore_latest(train_lib.abstract_train_state(cfg, mesh))
  ckpt.close()
  return restored.step, host_tree(restored.state)


def assert_trees_equal(a, b, what: str):
  import jax

  flat_a = jax.tree_util.tree_flatten_with_path(a)[0]
  flat_b = jax.tree.leaves(b)
  assert len(flat_a) == len(flat_b), what
  for (path, x), y in zip(flat_a, flat_b):
    x, y = np.asarray(x), np.asarray(y)
    assert x.dtype == y.dtype and x.shape == y.shape, (what, jax.tree_util.keystr(path))
    if not np.array_equal(x, y, equal_nan=True):
      diff = np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))
      raise AssertionError(f"{what}: {jax.tree_util.keystr(path)} differs (max |diff| {diff:.3g})")


_CACHE_SETTINGS = {"jax_compilation_cache_dir": "JAX_COMPILATION_CACHE_DIR",
                   "jax_persistent_cache_min_compile_time_secs":
                       "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                   "jax_persistent_cache_min_entry_size_bytes":
                       "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"}


def fast_compiles_fixture(tmp_path_factory):
  """Module fixture body: `jax_disable_most_optimizations` on (CPU compiles ~3x faster) and a
  persistent compilation cache in the session's temp dir, so that the subprocesses (which get
  the same settings through `subprocess_env`) load the executables this process compiled
  instead of compiling them again. Both are restored when the module ends."""
  import jax
  from jax.experimental.compilation_cache import compilation_cache

  cache_dir = str(tmp_path_factory.getbasetemp() / "jax-cache")
  values = {"jax_disable_most_optimizations": True, "jax_compilation_cache_dir": cache_dir,
            "jax_persistent_cache_min_compile_time_secs": 0.0,
            "jax_persistent_cache_min_entry_size_bytes": 0}
  old = {name: jax.config.values[name] for name in values}
  old_env = {env: os.environ.get(env) for env in _CACHE_SETTINGS.values()}
  for name, value in values.items():
    jax.config.update(name, value)
    if name in _CACHE_SETTINGS:
      os.environ[_CACHE_SETTINGS[name]] = str(value)
  compilation_cache.reset_cache()  # re-read the settings at the next compile
  yield
  for name, value in old.items():
    jax.config.update(name, value)
  for env, value in old_env.items():
    if value is None:
      os.environ.pop(env, None)
    else:
      os.environ[env] = value
  compilation_cache.reset_cache()


def adam_mu(opt_state):
  """Adam's first moment; after one step it is (1 - b1) * (gradient + weight_decay * params)."""
  import jax
  import optax

  found = [s.mu for s in jax.tree.leaves(
      opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
      if isinstance(s, optax.ScaleByAdamState)]
  assert len(found) == 1, "expected one ScaleByAdamState in the optimiser state"
  return found[0]
