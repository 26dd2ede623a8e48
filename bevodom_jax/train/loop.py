"""The training loop: `train_and_evaluate(cfg, workdir)`.

Resumes from the workdir's newest good checkpoint, feeds this process's host batches to the
jitted train step (`bevodom_jax.train.step`), logs metrics (`writer`), saves checkpoints
(`checkpoint`) and calls the periodic evaluation. Multi-process: `distributed.initialize` first,
every process runs the same loop on its own slice of the batch.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from typing import Any, Callable, Iterator

import jax
import numpy as np

from bevodom_jax import config as config_lib
from bevodom_jax import io_utils
from bevodom_jax.data import example_spec as spec
from bevodom_jax.data import input_pipeline
from bevodom_jax.train import checkpoint as checkpoint_lib
from bevodom_jax.train import distributed
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib
from bevodom_jax.train import writer as writer_lib

logger = logging.getLogger(__name__)


class NonFiniteError(FloatingPointError):
  """Loss or gradients became NaN/inf; the message names the step."""


def _manifest_hash(tfrecord_root: str, sequences: tuple[str, ...]) -> str:
  """Hash of the dataset's manifest, or of a per-sequence cache's manifests of `sequences`."""
  if not tfrecord_root:
    return ""
  path = os.path.join(tfrecord_root, spec.MANIFEST_NAME)
  if os.path.exists(path):
    return io_utils.sha256_file(path)[:16]
  paths = [os.path.join(tfrecord_root, s, spec.MANIFEST_NAME) for s in sequences]
  if not paths or not all(os.path.exists(p) for p in paths):
    return ""
  return hashlib.sha256("".join(io_utils.sha256_file(p) for p in paths).encode()).hexdigest()[:16]


def _default_train_iter_factory(
    cfg: config_lib.Config) -> Callable[[int], Iterator[train_lib.Batch]]:
  if not cfg.data.tfrecord_root:
    raise ValueError("data.tfrecord_root is empty: train_and_evaluate needs the TFRecord root "
                     "(the experiment runner sets it) or a train_iter_factory")

  def factory(start_step: int) -> Iterator[train_lib.Batch]:
    return iter(input_pipeline.train_dataset(
        cfg.data.tfrecord_root, cfg.data, global_batch=cfg.train.batch_size, seed=cfg.train.seed,
        process_index=jax.process_index(), process_count=jax.process_count(),
        start_step=start_step))

  return factory


def _scalars(metrics: dict[str, Any]) -> dict[str, float]:
  return {k: float(np.asarray(v)) for k, v in metrics.items()}


def train_and_evaluate(
    cfg: config_lib.Config, workdir: str, *,
    train_iter_factory: Callable[[int], Iterator[train_lib.Batch]] | None = None,
    eval_fn: Callable[[train_lib.TrainState, int], dict[str, Any]] | None = None,
    progress: bool = True) -> dict[str, Any]:
  """Trains `cfg` in `workdir` (resuming from its newest good checkpoint) and evaluates.

  Args:
    cfg: the resolved config.
    workdir: `<workdir>/{config.json, metrics.jsonl, tb/, checkpoints/<step>/...}`.
    train_iter_factory: `factory(start_step) -> iterator` of this process's host batches
      (`[train.batch_size / process_count, ...]` numpy dicts, DESIGN.md "Batch dict"), starting
      at data position `start_step` (exact resume); default: `input_pipeline.train_dataset`.
    eval_fn: `eval_fn(state, step) -> dict of scalars`, called every `train.eval_every` steps
      and at the end.
    progress: show the tqdm bar (process 0).
  Returns:
    summary: `final_step`, `start_step`, `restored_step`, `final_metrics`, `eval`,
    `steps_per_s`, `compile_s`, `checkpoint_steps`, `workdir`.
  Raises:
    NonFiniteError: NaN/inf loss or gradients (with `train.halt_on_nonfinite`); the checkpoints
      written before the bad step are kept, the bad state is never saved.
    checkpoint_lib.CheckpointMismatchError: the workdir's checkpoint does not fit the model.
  """
  tc = cfg.train
  distributed.initialize(cfg.mesh)
  mesh = sharding_lib.make_mesh(cfg.mesh)
  sharding_lib.check_global_batch(tc.batch_size, mesh)
  if tc.log_every < 1:
    raise ValueError(f"train.log_every: expected >= 1, got {tc.log_every}")
  workdir = os.path.abspath(workdir)
  is_main = jax.process_index() == 0
  config_dict = config_lib.to_dict(cfg)
  if is_main:
    os.makedirs(workdir, exist_ok=True)
    io_utils.write_atomic(os.path.join(workdir, "config.json"),
                          json.dumps(config_dict, indent=2, sort_keys=True))

  writer = writer_lib.MetricWriter(workdir, enabled=is_main)
  ckpt = checkpoint_lib.Checkpointer(os.path.join(workdir, "checkpoints"),
                                     save_every=tc.checkpoint_every, keep=tc.keep_checkpoints)
  manifest_hash = _manifest_hash(cfg.data.tfrecord_root, cfg.data.train_sequences)
  init_rng, dropout_rng = train_lib.init_rngs(tc.seed)

  restored = ckpt.restore_latest(train_lib.abstract_train_state(cfg, mesh), config_dict)
  if restored is not None:
    state, start_step = restored.state, restored.step
    old_hash = restored.meta.get("data_manifest_hash", "")
    if old_hash and manifest_hash and old_hash != manifest_hash:
      logger.warning("resuming step %d on different data: manifest hash %s -> %s", start_step,
                     old_hash, manifest_hash)
    logger.info("restored checkpoint step %d from %s", start_step, ckpt.directory)
  else:
    state, start_step = train_lib.create_train_state(cfg, mesh, init_rng), 0

  step_fn = train_lib.make_train_step(cfg, mesh)
  rng = sharding_lib.put_replicated(dropout_rng, mesh)
  factory = train_iter_factory or _default_train_iter_factory(cfg)

  def meta(step: int) -> dict[str, Any]:
    return {"data_manifest_hash": manifest_hash, "config_hash": config_lib.config_hash(cfg),
            "data_position": {"start_step": step, "examples_seen": step * tc.batch_size},
            "rng": {"seed": tc.seed, "dropout": "fold_in(split(key(seed))[1], step)"},
            "process_count": jax.process_count(), "num_devices": mesh.size}

  pending: list[tuple[int, dict[str, jax.Array]]] = []
  last_metrics: dict[str, float] = {}
  eval_results: dict[str, Any] = {}
  compile_s = None
  checkpoint_steps: list[int] = []
  timer = {"t": time.perf_counter(), "step": start_step, "steps_per_s": None}

  def flush(step: int, log: bool) -> None:
    """Fetches the pending per-step metrics, checks them, and logs those of `step`."""
    nonlocal last_metrics
    if not pending:
      return
    fetched = jax.device_get([m for _, m in pending])
    steps = [s for s, _ in pending]
    pending.clear()
    for s, m in zip(steps, fetched):
      if not bool(m["finite"]) and tc.halt_on_nonfinite:
        good = ckpt.latest_step()
        raise NonFiniteError(
            f"non-finite training at step {s}: loss={float(m['loss'])}, "
            f"grad_norm={float(m['grad_norm'])} (lr={float(m['lr']):.3g}); stopped without "
            f"saving it; last good checkpoint: "
            f"{'none' if good is None else os.path.join(ckpt.directory, str(good))}")
    last_metrics = {k: v for k, v in _scalars(fetched[-1]).items()}
    last_metrics["finite"] = bool(fetched[-1]["finite"])
    if log:
      now = time.perf_counter()
      done = step - timer["step"]
      steps_per_s = done / max(now - timer["t"], 1e-9)
      timer.update(t=now, step=step, steps_per_s=steps_per_s)
      scalars = {f"train/{k}": v for k, v in last_metrics.items() if k != "finite"}
      scalars.update({"train/steps_per_s": steps_per_s,
                      "train/examples_per_s": steps_per_s * tc.batch_size})
      if compile_s is not None and not writer.logged_compile:
        scalars["train/compile_s"] = compile_s
        writer.logged_compile = True
      writer.write(step, scalars)
      writer.progress_postfix(loss=last_metrics["loss"], steps_per_s=steps_per_s)

  def run_eval(step: int) -> None:
    nonlocal eval_results
    if eval_fn is None:
      return
    with jax.transfer_guard("allow"):
      result = eval_fn(state, step)
    eval_results = dict(result or {})
    numeric = {f"eval/{k}": float(v) for k, v in eval_results.items()
               if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)}
    if numeric:
      writer.write(step, numeric)

  writer.start_progress(total=tc.steps, initial=start_step, enabled=progress)
  train_iter = factory(start_step) if start_step < tc.steps else None
  try:
    for step in range(start_step + 1, tc.steps + 1):
      with jax.transfer_guard("disallow"):
        try:
          host_batch = train_lib.select_batch(next(train_iter), train_lib.TRAIN_KEYS)
        except StopIteration:
          raise RuntimeError(f"the training data ended at data position {step - 1} (step {step} "
                             f"of train.steps={tc.steps}); the iterator must repeat") from None
        batch = sharding_lib.host_to_global(host_batch, mesh, tc.batch_size)
        if compile_s is None:
          t0 = time.perf_counter()
          compiled = step_fn.lower(state, batch, rng).compile()
          compile_s = time.perf_counter() - t0
          timer["t"] += compile_s  # steps/s excludes compilation
        state, metrics = compiled(state, batch, rng)
        pending.append((step, metrics))
      writer.progress_update(1)
      save_now = ckpt.should_save(step) or step == tc.steps
      if step % tc.log_every == 0 or save_now:
        flush(step, log=step % tc.log_every == 0 or step == tc.steps)
      if save_now:
        if ckpt.save(step, state, config_dict, meta(step), force=step == tc.steps):
          checkpoint_steps.append(step)
      if tc.eval_every > 0 and step % tc.eval_every == 0 and step != tc.steps:
        run_eval(step)
    final_step = max(start_step, tc.steps)
    run_eval(final_step)
  finally:
    writer.close()
    ckpt.close()  # waits for the async saves
  return {
      "workdir": workdir,
      "start_step": start_step,
      "restored_step": None if restored is None else restored.step,
      "skipped_damaged_checkpoints": [] if restored is None else restored.skipped,
      "final_step": final_step,
      "final_metrics": last_metrics,
      "eval": eval_results,
      "steps_per_s": timer["steps_per_s"],
      "compile_s": compile_s,
      "checkpoint_steps": checkpoint_steps,
      "num_devices": mesh.size,
      "process_count": jax.process_count(),
  }
