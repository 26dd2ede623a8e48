"""Optimiser and schedule (against NumPy twins), the bf16 step, eval_step, the training loop
(metrics.jsonl, checkpoints, eval, resume), NaN halting, and the params export on a plain CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import _train_testlib as lib
from bevodom_jax import config as config_lib
from bevodom_jax.eval import export
from bevodom_jax.reference import losses as ref_losses
from bevodom_jax.train import loop as train_loop, sharding, step as train_lib, writer

CFG = lib.test_config()
fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)


# ---------------------------------------------------------------------------------------------
# Optimiser and schedule (no model).


@pytest.mark.parametrize("warmup", [0, 10])
def test_lr_schedule_matches_closed_form(warmup):
  tc = config_lib.TrainConfig(learning_rate=1e-3, lr_decay=0.5, lr_decay_steps=100,
                              warmup_steps=warmup)
  schedule = jax.jit(train_lib.make_lr_schedule(tc))
  for step in [0, 1, 5, 9, 10, 50, 100, 250, 1000]:
    expected = 1e-3 * 0.5 ** (step / 100)
    if warmup:
      expected *= min(1.0, (step + 1) / warmup)
    np.testing.assert_allclose(float(schedule(step)), expected, rtol=1e-6, err_msg=f"step {step}")


def _numpy_adam_l2(params, grads_fn, steps, lr, wd, clip=0.0, b1=0.9, b2=0.999, eps=1e-8,
                   decoupled=False):
  """torch `Adam(weight_decay=wd)` after optional `clip_grad_norm_`, written out (float64);
  `decoupled=True`: torch `AdamW` instead."""
  p = {k: np.asarray(v, np.float64) for k, v in params.items()}
  m = {k: np.zeros_like(v) for k, v in p.items()}
  v = {k: np.zeros_like(x) for k, x in p.items()}
  for t in range(1, steps + 1):
    g = grads_fn(p)
    if clip > 0:
      norm = np.sqrt(sum(np.sum(x * x) for x in g.values()))
      if norm > clip:
        g = {k: x * clip / norm for k, x in g.items()}
    for k in p:
      gk = g[k] if decoupled else g[k] + wd * p[k]  # coupled L2: decay goes through the moments
      m[k] = b1 * m[k] + (1 - b1) * gk
      v[k] = b2 * v[k] + (1 - b2) * gk * gk
      m_hat, v_hat = m[k] / (1 - b1**t), v[k] / (1 - b2**t)
      p[k] = p[k] - lr * (m_hat / (np.sqrt(v_hat) + eps) + (wd * p[k] if decoupled else 0.0))
  return p


@pytest.mark.parametrize("clip", [0.0, 0.5])
def test_optimizer_is_coupled_l2_adam(clip):
  tc = config_lib.TrainConfig(learning_rate=0.1, weight_decay=0.3, lr_decay=1.0, grad_clip_norm=clip)
  tx = train_lib.make_optimizer(tc)
  params = {"a": np.array([1.0, -2.0, 0.5], np.float32), "b": np.array([[3.0]], np.float32)}
  target = {"a": np.array([0.2, 0.1, -0.4]), "b": np.array([[1.0]])}

  def grads_np(p):
    return {k: 2.0 * (p[k] - target[k]) for k in p}

  @jax.jit
  def run(p):
    state = tx.init(p)
    for _ in range(4):
      g = jax.tree.map(lambda x, t: 2.0 * (x - t), p, target)
      updates, state = tx.update(g, state, p)
      p = jax.tree.map(lambda x, u: x + u, p, updates)
    return p

  got = run(params)
  want = _numpy_adam_l2(params, grads_np, 4, lr=0.1, wd=0.3, clip=clip)
  # optax runs in float32: the bias correction 1 - b2**t (t = 2: 0.002) cancels ~5e-5 relative
  # of float32 precision, so each update of size lr = 0.1 is off by up to ~5e-6; 4 steps: 2e-5.
  for k in params:
    np.testing.assert_allclose(np.asarray(got[k]), want[k], rtol=0, atol=2e-5)
  # Decoupled decay (AdamW) gives different numbers: the test can tell the two apart.
  adamw = _numpy_adam_l2(params, grads_np, 4, lr=0.1, wd=0.3, clip=clip, decoupled=True)
  assert np.abs(adamw["a"] - np.asarray(got["a"])).max() > 1e-2


# ---------------------------------------------------------------------------------------------
# Steps with the real model.


@pytest.fixture(scope="module")
def mesh8():
  return sharding.make_mesh(config_lib.MeshConfig(num_devices=8))


@pytest.fixture(scope="module")
def host_state(mesh8):
  return lib.host_tree(train_lib.create_train_state(CFG, mesh8,
                                                   train_lib.init_rngs(CFG.train.seed)[0]))


def _step(cfg, mesh, host_state, batch):
  rep = sharding.replicated(mesh)
  step = train_lib.make_train_step(cfg, mesh)
  new_state, metrics = step(jax.device_put(host_state, rep),
                            sharding.host_to_global(batch, mesh, cfg.train.batch_size),
                            jax.device_put(train_lib.init_rngs(cfg.train.seed)[1], rep))
  return lib.host_tree(new_state), lib.host_tree(metrics)


def test_bfloat16_step(mesh8, host_state):
  """bf16 compute, fp32 params and optimiser state; the loss is close to the fp32 loss."""
  cfg16 = lib.test_config("model.dtype=bfloat16")
  batch = lib.synthetic_batch(CFG, 0)
  state16, metrics16 = _step(cfg16, mesh8, host_state, batch)
  state32, metrics32 = _step(CFG, mesh8, host_state, batch)
  assert bool(metrics16["finite"])
  for leaf in jax.tree.leaves((state16.params, state16.opt_state, state16.batch_stats)):
    assert leaf.dtype in (np.float32, np.int32), leaf.dtype
  # bf16 keeps 8 mantissa bits (2^-9 = 0.2 % per rounding, vs 6e-8 in fp32) through ~25 layers
  # with train-mode BatchNorm on a random-init model whose fp32 step already moves by percents
  # under a batch permutation (test_sharding.py): the loss agrees to ~10 % (seen 8.6 %), and the
  # gradient keeps its direction.
  np.testing.assert_allclose(metrics16["loss"], metrics32["loss"], rtol=0.2)
  g16, g32 = lib.adam_mu(state16.opt_state), lib.adam_mu(state32.opt_state)
  dot = sum(np.vdot(a.astype(np.float64), b) for a, b in zip(jax.tree.leaves(g16), jax.tree.leaves(g32)))
  cosine = dot / np.sqrt(sum(np.vdot(a.astype(np.float64), a) for a in jax.tree.leaves(g16)) *
                         sum(np.vdot(b.astype(np.float64), b) for b in jax.tree.leaves(g32)))
  print(f"bf16 vs fp32: loss {metrics16['loss']:.5f} vs {metrics32['loss']:.5f}, gradient cosine "
        f"{cosine:.4f}")
  assert cosine > 0.9, cosine
  changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state16.params),
                                                       jax.tree.leaves(host_state.params))]
  assert sum(changed) > 0.9 * len(changed)


def test_eval_step_masked_global_means(mesh8, host_state):
  """eval_step: poses per row (independent of the other rows), loss terms as masked means over
  the global batch (against the NumPy loss on the real rows), jit and shard_map forms agree."""
  batch = lib.synthetic_batch(CFG, 5)
  batch["mask"] = np.array([True] * 5 + [False] * 3)
  state = jax.device_put(host_state, sharding.replicated(mesh8))
  step = train_lib.make_eval_step(CFG, mesh8)
  pose, metrics = lib.host_tree(step(state, sharding.host_to_global(batch, mesh8)))
  assert pose["xy"].shape == (8, 2) and pose["cossin"].shape == (8, 2)
  _, want = ref_losses.pose_loss(pose["xy"][:5], pose["cossin"][:5], batch["rel_3dof"][:5],
                                 CFG.loss.rotation_form, CFG.loss.rotation_weight)
  for name, value in want.items():
    np.testing.assert_allclose(metrics[name], value, rtol=1e-5, atol=1e-6, err_msg=name)
  assert float(metrics["count"]) == 5
  # Padding rows with other content: the real rows' poses do not change (BN running stats).
  other = lib.synthetic_batch(CFG, 6)
  mixed = {k: np.concatenate([batch[k][:5], other[k][5:]]) if k != "mask" else batch[k]
           for k in batch}
  pose2, metrics2 = lib.host_tree(step(state, sharding.host_to_global(mixed, mesh8)))
  np.testing.assert_allclose(pose2["xy"][:5], pose["xy"][:5], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(metrics2["loss"], metrics["loss"], rtol=1e-5)
  pose_jit, metrics_jit = lib.host_tree(
      train_lib.make_eval_step(CFG, mesh8, "jit")(state, sharding.host_to_global(batch, mesh8)))
  np.testing.assert_allclose(pose_jit["xy"], pose["xy"], rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(metrics_jit["loss"], metrics["loss"], rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# The loop.


@pytest.mark.slow
def test_train_and_evaluate_logs_checkpoints_and_resumes(tmp_path):
  workdir = str(tmp_path / "run")
  cfg = lib.test_config("train.steps=4", "train.checkpoint_every=2", "train.log_every=2",
                        "train.eval_every=2")
  calls, evals = [], []

  def eval_fn(state, step):
    evals.append((step, int(jax.device_get(state.step))))
    return {"score": float(step), "note": "text is kept out of the scalars"}

  summary = train_loop.train_and_evaluate(cfg, workdir, train_iter_factory=lib.batch_factory(
      cfg, calls=calls), eval_fn=eval_fn, progress=False)
  assert calls == [0]
  assert evals == [(2, 2), (4, 4)]
  assert summary["final_step"] == 4 and summary["start_step"] == 0
  assert summary["checkpoint_steps"] == [2, 4] and summary["num_devices"] == 8
  assert summary["eval"]["score"] == 4.0 and summary["compile_s"] > 0
  json.dumps(summary)  # the runner may write it as JSON

  records = writer.read_metrics(workdir)
  train_records = [r for r in records if "train/loss" in r]
  assert [r["step"] for r in train_records] == [2, 4]
  for key in ("train/loss", "train/trans_l1", "train/rot_l1", "train/trans_err_m",
              "train/yaw_err_deg", "train/lr", "train/grad_norm", "train/param_norm",
              "train/steps_per_s", "train/examples_per_s"):
    assert all(np.isfinite(r[key]) for r in train_records), key
  assert "train/compile_s" in train_records[0] and "train/compile_s" not in train_records[1]
  assert [r["step"] for r in records if "eval/score" in r] == [2, 4]
  np.testing.assert_allclose(train_records[1]["train/lr"],
                             float(train_lib.make_lr_schedule(cfg.train)(3)), rtol=1e-6)

  assert sorted(os.listdir(os.path.join(workdir, "checkpoints")), key=int) == ["2", "4"]
  for item in ("state", "config", "meta"):
    assert os.path.isdir(os.path.join(workdir, "checkpoints", "4", item))
  with open(os.path.join(workdir, "config.json")) as f:
    assert config_lib.from_dict(config_lib.Config, json.load(f)) == cfg
  assert any(name.startswith("events") for name in os.listdir(os.path.join(workdir, "tb")))

  # Longer run in the same workdir: resumes from step 4 at data position 4.
  calls.clear()
  cfg6 = lib.test_config("train.steps=6", "train.checkpoint_every=2", "train.log_every=2")
  summary = train_loop.train_and_evaluate(cfg6, workdir, train_iter_factory=lib.batch_factory(
      cfg6, calls=calls), progress=False)
  assert calls == [4]
  assert summary["restored_step"] == 4 and summary["final_step"] == 6
  assert [r["step"] for r in writer.read_metrics(workdir) if "train/loss" in r] == [2, 4, 6]


@pytest.mark.slow
def test_nonfinite_loss_stops_and_keeps_good_checkpoint(tmp_path):
  workdir = str(tmp_path / "nan")
  cfg = lib.test_config("train.steps=4", "train.checkpoint_every=2", "train.log_every=4")
  with pytest.raises(train_loop.NonFiniteError, match=r"step 3\b.*last good checkpoint: .*2"):
    # Data position 2 (the third update) carries a NaN pixel.
    train_loop.train_and_evaluate(cfg, workdir,
                                  train_iter_factory=lib.batch_factory(cfg, nan_at=2),
                                  progress=False)
  assert os.listdir(os.path.join(workdir, "checkpoints")) == ["2"]
  step, state = lib.restore_final(workdir, cfg, sharding.make_mesh(cfg.mesh))
  assert step == 2 and int(state.step) == 2
  assert all(np.isfinite(x).all() for x in jax.tree.leaves(state.params))


# ---------------------------------------------------------------------------------------------
# Export.

_PLAIN_CPU_SCRIPT = r"""
import json, sys
import jax, numpy as np
from bevodom_jax import config as config_lib
from bevodom_jax import models
from bevodom_jax.eval import export
assert len(jax.devices()) == 1 and jax.devices()[0].platform == "cpu", jax.devices()
manifest = export.load_manifest(sys.argv[1])
cfg = config_lib.from_dict(config_lib.Config, manifest["config"])
variables = export.load_params(sys.argv[1])
batch = dict(np.load(sys.argv[2]))
model = models.build_model(cfg.model)
pose, _ = jax.jit(lambda v, b: model.apply(v, b["images"], b["K"], b["cam_to_ego"], train=False))(
    variables, batch)
np.save(sys.argv[3], np.concatenate([np.asarray(pose["xy"]), np.asarray(pose["cossin"])], 1))
"""


@pytest.mark.slow
def test_export_loads_on_plain_cpu(tmp_path, mesh8, host_state):
  """export_params -> load_params in a fresh process with one CPU device (no mesh, no pickle):
  the same poses as eval_step on the 8-device mesh."""
  state = jax.device_put(host_state, sharding.replicated(mesh8))
  path = export.export_params(state, tmp_path / "export", config=config_lib.to_dict(CFG))
  names = sorted(os.listdir(path))
  assert "manifest.json" in names and all(n.endswith(".npy") or n == "manifest.json" for n in names)
  loaded = export.load_params(path)
  lib.assert_trees_equal(loaded, {"params": host_state.params,
                                  "batch_stats": host_state.batch_stats}, "export round trip")

  batch = lib.synthetic_batch(CFG, 7)
  np.savez(tmp_path / "batch.npz", **{k: batch[k] for k in ("images", "K", "cam_to_ego")})
  pose_want, _ = lib.host_tree(train_lib.make_eval_step(CFG, mesh8)(
      state, sharding.host_to_global(batch, mesh8)))
  env = lib.subprocess_env(JAX_PLATFORMS="cpu")
  env["XLA_FLAGS"] = env.get("XLA_FLAGS", "").replace(
      "--xla_force_host_platform_device_count=8", "")
  subprocess.run([sys.executable, "-c", _PLAIN_CPU_SCRIPT, path, str(tmp_path / "batch.npz"),
                  str(tmp_path / "pose.npy")], env=env, check=True, timeout=300)
  got = np.load(tmp_path / "pose.npy")
  np.testing.assert_allclose(got[:, :2], pose_want["xy"], rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(got[:, 2:], pose_want["cossin"], rtol=1e-4, atol=1e-5)


def test_export_dtypes_and_damage(tmp_path):
  import ml_dtypes

  tree = {"params": {"w": np.arange(6, dtype=np.float32).reshape(2, 3),
                     "h": np.array([1.5, -2.25], dtype=ml_dtypes.bfloat16),
                     "n": np.array([3, 4], np.int32)}}
  path = export.export_params(tree, tmp_path / "e")
  loaded = export.load_params(path)
  for k, v in tree["params"].items():
    assert loaded["params"][k].dtype == v.dtype and np.array_equal(loaded["params"][k], v), k
  with open(os.path.join(path, "manifest.json")) as f:
    entry = next(e for e in json.load(f)["arrays"] if e["key"] == "params/w")
  with open(os.path.join(path, entry["file"]), "r+b") as f:
    f.seek(-4, os.SEEK_END)
    f.write(b"\x00\x00\x80\x7f")
  with pytest.raises(ValueError, match="sha256 mismatch for 'params/w'"):
    export.load_params(path)


def test_ema_params_follow_the_closed_form_and_serve_inference(mesh8):
  """train.ema_decay: ema_0 = params_0, ema_{t+1} = d_t ema_t + (1 - d_t) params_{t+1} with
  d_t = min(decay, (1 + t) / (10 + t)); eval_step and export read the average."""
  cfg = lib.test_config("train.ema_decay=0.5")
  state0 = lib.host_tree(train_lib.create_train_state(cfg, mesh8,
                                                      train_lib.init_rngs(cfg.train.seed)[0]))
  lib.assert_trees_equal(state0.ema_params, state0.params, "ema at init")
  state1, _ = _step(cfg, mesh8, state0, lib.synthetic_batch(cfg, 0))
  state2, _ = _step(cfg, mesh8, state1, lib.synthetic_batch(cfg, 1))
  want = state0.params
  for t, params in enumerate((state1.params, state2.params)):
    d = min(0.5, (1 + t) / (10 + t))
    want = jax.tree.map(lambda e, p, d=d: d * e + (1 - d) * p, want, params)
  for got, ref in zip(jax.tree.leaves(state2.ema_params), jax.tree.leaves(want)):
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-7)
  assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state2.ema_params),
                                                      jax.tree.leaves(state2.params)))
  batch = dict(lib.synthetic_batch(cfg, 2), mask=np.ones(cfg.train.batch_size, bool))
  rep = sharding.replicated(mesh8)
  eval_step = train_lib.make_eval_step(cfg, mesh8)
  glob = sharding.host_to_global(batch, mesh8, cfg.train.batch_size)
  pose_ema, _ = eval_step(jax.device_put(state2, rep), glob)
  swapped = state2.replace(params=state2.ema_params, ema_params={})
  pose_ref, _ = eval_step(jax.device_put(swapped, rep), glob)
  np.testing.assert_array_equal(np.asarray(pose_ema["xy"]), np.asarray(pose_ref["xy"]))
  off = state2.replace(ema_params={})
  pose_raw, _ = eval_step(jax.device_put(off, rep), glob)
  assert not np.array_equal(np.asarray(pose_raw["xy"]), np.asarray(pose_ema["xy"]))


def test_ema_decay_out_of_range_is_named():
  with pytest.raises(ValueError, match="train.ema_decay"):
    train_lib.make_optimizer(lib.test_config("train.ema_decay=1.0").train)
