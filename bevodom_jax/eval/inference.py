"""Inference: a trained state -> per-pair 3-DoF predictions, the periodic eval, loading a state.

- `make_predict_fn(cfg, state)`: batch dict -> f[B, 3] (x, y, yaw) of `T_{t+1<-t}`, run on this
  process's own devices (evaluation runs on process 0 alone).
- `make_periodic_eval(cfg)`: the `eval_fn(state, step)` that `train.loop.train_and_evaluate` calls.
- `load_state(cfg, checkpoint)`: the train state of a checkpoints folder or one step folder;
  raises `CheckpointLoadError` on any problem the user can fix.

Importing this module never imports TensorFlow (`bevodom_jax.data.input_pipeline` does so lazily).
"""

from __future__ import annotations

import os
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh

from bevodom_jax import config as config_lib
from bevodom_jax import poses as poses_lib
from bevodom_jax.data import input_pipeline
from bevodom_jax.train import checkpoint as checkpoint_lib
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib


class CheckpointLoadError(ValueError):
  """`load_state` could not load the checkpoint: no such folder, none in it, mismatch, damage."""


def local_mesh() -> Mesh:
  """A mesh of this process's own devices: evaluation runs on process 0 alone."""
  return Mesh(np.array(jax.local_devices()), (sharding_lib.DATA_AXIS,))


def to_local(state: Any, mesh: Mesh) -> Any:
  """A (replicated, possibly multi-process) train state -> host copy -> replicated on `mesh`."""
  with jax.transfer_guard("allow"):
    host = jax.tree.map(lambda x: np.asarray(x.addressable_data(0)) if isinstance(
        x, jax.Array) else x, state)
    return sharding_lib.put_replicated(host, mesh)


def mirror_batch(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Eval batch (images f32[B, 2, H, W, 3], K, cam_to_ego[, rel_3dof]) -> the same pairs
  flipped left-right: images reversed along W, K and cam_to_ego by `poses.mirror_rig`, the
  target (x, -y, -yaw)."""
  images = np.asarray(batch["images"])
  K, cam_to_ego = poses_lib.mirror_rig(batch["K"], batch["cam_to_ego"], images.shape[3])
  out = dict(batch, images=images[:, :, :, ::-1], K=K.astype(np.asarray(batch["K"]).dtype),
             cam_to_ego=cam_to_ego.astype(np.asarray(batch["cam_to_ego"]).dtype))
  if "rel_3dof" in batch:
    rel = np.asarray(batch["rel_3dof"])
    out["rel_3dof"] = (rel * poses_lib.MIRROR_3DOF).astype(rel.dtype)
  return out


def make_predict_fn(cfg: config_lib.Config, state: Any) -> Callable[[dict[str, np.ndarray]],
                                                                     np.ndarray]:
  """batch dict -> f[B, 3] (x, y, yaw) of T_{t+1<-t}, on this process's devices; with
  `eval.mirror_average`, the mean with the un-mirrored estimate of the flipped pairs."""
  mesh = local_mesh()
  local_state = to_local(state, mesh)
  step = train_lib.make_eval_step(cfg, mesh)
  n_dev = mesh.size
  mirror = cfg.eval.mirror_average

  def predict(batch: dict[str, np.ndarray]) -> np.ndarray:
    host = train_lib.select_batch(batch, train_lib.EVAL_KEYS)
    n = host["images"].shape[0]
    pad = (-n) % n_dev  # the eval batch must split over the local devices
    if pad:
      host = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) for k, v in host.items()}
    if mirror:  # the flipped pairs ride in the same call, after the originals
      flipped = mirror_batch(host)
      host = {k: np.concatenate([v, flipped[k]]) for k, v in host.items()}
    with jax.transfer_guard("allow"):
      pose, _ = step(local_state, sharding_lib.host_to_global(host, mesh, len(host["images"])))
      pose = jax.device_get(pose)
    xy, cossin = np.asarray(pose["xy"], np.float64), np.asarray(pose["cossin"], np.float64)
    xyyaw = np.concatenate([xy, poses_lib.cossin_to_yaw(cossin)[:, None]], axis=1)
    if mirror:
      return poses_lib.mirror_average(xyyaw[:n], xyyaw[n + pad:2 * n + pad])
    return xyyaw[:n]

  return predict


def make_periodic_eval(cfg: config_lib.Config, max_batches: int = 25
                       ) -> Callable[[Any, int], dict[str, float]]:
  """eval_fn(state, step) for training: per-pair errors on the first batches of each test seq."""

  def eval_fn(state: Any, step: int) -> dict[str, float]:
    predict = make_predict_fn(cfg, state)
    out = {}
    for seq in cfg.data.test_sequences:
      data = input_pipeline.eval_dataset(
          cfg.data.tfrecord_root, cfg.data, seq, batch_size=cfg.eval.batch_size,
          frame_step=config_lib.eval_frame_step(cfg.data, seq))
      t_err, yaw_err = [], []
      for i, batch in enumerate(data):
        if i >= max_batches:
          break
        keep = np.asarray(batch["mask"], bool)
        pred, gt = predict(batch)[keep], np.asarray(batch["rel_3dof"])[keep]
        t_err.append(np.linalg.norm(pred[:, :2] - gt[:, :2], axis=1))
        dyaw = poses_lib.wrap_yaw_atan2(pred[:, 2] - gt[:, 2])
        yaw_err.append(np.degrees(np.abs(dyaw)))
      out[f"{seq}/trans_err_m"] = float(np.mean(np.concatenate(t_err)))
      out[f"{seq}/yaw_err_deg"] = float(np.mean(np.concatenate(yaw_err)))
    return out

  return eval_fn


def load_state(cfg: config_lib.Config, checkpoint: str) -> train_lib.TrainState:
  """The train state of `checkpoint`: a checkpoints folder (newest good step) or one step folder.

  Raises `CheckpointLoadError` (message starting `--checkpoint`) when the folder does not exist,
  holds no checkpoint, or its checkpoint does not fit `cfg` or is damaged.
  """
  checkpoint = os.path.abspath(checkpoint)
  if not os.path.isdir(checkpoint):
    raise CheckpointLoadError(f"--checkpoint {checkpoint}: no such folder")
  step = None
  if os.path.basename(checkpoint).isdigit():
    checkpoint, step = os.path.dirname(checkpoint), int(os.path.basename(checkpoint))
  mesh = sharding_lib.make_mesh(cfg.mesh)
  abstract = train_lib.abstract_train_state(cfg, mesh)
  ckpt = checkpoint_lib.Checkpointer(checkpoint, save_every=1, keep=1 << 30)
  try:
    if step is None:
      restored = ckpt.restore_latest(abstract, config_lib.to_dict(cfg))
    else:
      restored = ckpt.restore_step(step, abstract, config_lib.to_dict(cfg))
  except (checkpoint_lib.CheckpointMismatchError, checkpoint_lib.CheckpointDamagedError) as e:
    raise CheckpointLoadError(f"--checkpoint: {e}") from None
  finally:
    ckpt.close()
  if restored is None:
    raise CheckpointLoadError(f"--checkpoint {checkpoint}: holds no checkpoint")
  return restored.state
