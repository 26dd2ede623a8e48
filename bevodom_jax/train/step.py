"""The train state, the optimiser and the sharded train/eval steps (`train_and_evaluate` runs them).

Data parallelism over one `('data',)` mesh (`bevodom_jax.train.sharding`): params, BatchNorm
statistics and optimiser state replicated, batches sharded on their leading axis. The step body is
written once and runs in two forms:

- "shard_map" (default, `train.step_form`): `jax.shard_map` over `'data'`; the body sees the
  device-local batch, casts the params to device-varying, and reduces gradients and metrics with
  an explicit `lax.pmean`; BatchNorm reduces its statistics over `'data'`
  (`build_model(..., bn_axis_name="data")`). The only collectives are these all-reduces.
- "jit": `jax.jit` with explicit in/out shardings; the body sees the global batch and GSPMD
  partitions it. Same numbers, but XLA's partitioner all-gathers activations around grouped
  convolutions and the transpose of edge padding (DESIGN.md), so it is not the default.

Both give global-batch BatchNorm statistics and global-batch means (tests/test_sharding.py).
Dropout keys: `fold_in(key, step)` under jit (one mask over the global batch), additionally
`fold_in(., axis_index)` under shard_map, so the two forms draw different masks (same
distribution); the equality tests run with dropout off.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, PartitionSpec as P

from bevodom_jax import config as config_lib
from bevodom_jax import models
from bevodom_jax import poses
from bevodom_jax.train import losses
from bevodom_jax.train import sharding as sharding_lib

Batch = dict[str, Any]
# Batch fields the train step reads (the input pipeline may send more; they are ignored).
TRAIN_KEYS = ("images", "K", "cam_to_ego", "rel_3dof")
EVAL_KEYS = ("images", "K", "cam_to_ego", "rel_3dof", "mask")


@flax.struct.dataclass
class TrainState:
  """Everything a step changes. The model and the optax transform stay outside (static)."""

  step: jax.Array  # i32[]: number of updates applied
  params: Any
  batch_stats: Any
  opt_state: Any
  # The moving average of `params` (`train.ema_decay` > 0), else {}; what inference uses.
  ema_params: Any = flax.struct.field(default_factory=dict)

  @property
  def inference_params(self) -> Any:
    return self.ema_params if self.ema_params else self.params


# ---------------------------------------------------------------------------------------------
# Optimiser.


def make_lr_schedule(train_cfg: config_lib.TrainConfig) -> optax.Schedule:
  """lr(step) = learning_rate * min(1, (step + 1) / warmup_steps) * lr_decay ** (step / lr_decay_steps).

  Linear warmup (the first update already uses lr / warmup_steps), then the continuous
  exponential decay of docs/reference.md §6 (the authors' per-epoch `ExponentialLR(0.95)` with
  epochs counted as
  `lr_decay_steps` steps, not staircased).
  """
  if train_cfg.lr_decay_steps < 1:
    raise ValueError(f"train.lr_decay_steps: expected >= 1, got {train_cfg.lr_decay_steps}")
  if not 0.0 < train_cfg.lr_decay <= 1.0:
    raise ValueError(f"train.lr_decay: expected in (0, 1], got {train_cfg.lr_decay}")
  if train_cfg.warmup_steps < 0:
    raise ValueError(f"train.warmup_steps: expected >= 0, got {train_cfg.warmup_steps}")
  lr, decay = train_cfg.learning_rate, train_cfg.lr_decay
  decay_steps, warmup = train_cfg.lr_decay_steps, train_cfg.warmup_steps

  def schedule(step):
    step = jnp.asarray(step, jnp.float32)
    factor = decay ** (step / decay_steps)
    if warmup > 0:
      factor = factor * jnp.minimum(1.0, (step + 1.0) / warmup)
    return lr * factor

  return schedule


def make_optimizer(train_cfg: config_lib.TrainConfig) -> optax.GradientTransformation:
  """docs/reference.md §6: `chain([clip_by_global_norm], add_decayed_weights(wd), adam(schedule))`.

  Coupled L2 (torch `Adam(weight_decay=...)`: the decay term goes through Adam's moments), not
  AdamW; applied to every parameter as torch does. Clipping (on the raw gradients, as
  `clip_grad_norm_` before `optimizer.step()`) only when `grad_clip_norm > 0`.
  """
  if not 0.0 <= train_cfg.ema_decay < 1.0:  # checked here: every state and step builds this
    raise ValueError(f"train.ema_decay: expected in [0, 1), got {train_cfg.ema_decay}")
  if train_cfg.freeze_backbone_steps < 0:
    raise ValueError(f"train.freeze_backbone_steps: expected >= 0, got "
                     f"{train_cfg.freeze_backbone_steps}")
  parts = []
  if train_cfg.grad_clip_norm > 0:
    parts.append(optax.clip_by_global_norm(train_cfg.grad_clip_norm))
  parts.append(optax.add_decayed_weights(train_cfg.weight_decay))
  parts.append(optax.adam(make_lr_schedule(train_cfg)))
  return optax.chain(*parts)


# The TrainConfig fields `make_optimizer` and the state update (ema_decay) read; the others (steps, logging, ...) are dropped from
# the compile-cache keys so that runs differing only there share one compiled step.
_OPTIMIZER_FIELDS = ("learning_rate", "weight_decay", "lr_decay", "lr_decay_steps", "warmup_steps",
                     "grad_clip_norm", "ema_decay", "freeze_backbone_steps")


def _optimizer_cfg(train_cfg: config_lib.TrainConfig) -> config_lib.TrainConfig:
  return config_lib.TrainConfig(**{name: getattr(train_cfg, name) for name in _OPTIMIZER_FIELDS})


# ---------------------------------------------------------------------------------------------
# Model and state.


def build_model(model_cfg: config_lib.ModelConfig, bn_axis_name: str | None = None):
  """`models.build_model`, with BatchNorm reducing over `bn_axis_name` when given."""
  if bn_axis_name is None:
    return models.build_model(model_cfg)
  if "bn_axis_name" not in inspect.signature(models.build_model).parameters:
    raise NotImplementedError(
        "the shard_map train step needs models.build_model(model_cfg, bn_axis_name=...) so that "
        "BatchNorm uses global-batch statistics (DESIGN.md, 'Module contracts')")
  return models.build_model(model_cfg, bn_axis_name=bn_axis_name)


def dummy_inputs(data_cfg: config_lib.DataConfig, batch: int = 1) -> tuple[jax.Array, ...]:
  """Shape-only model inputs: images f32[B, 2, H, W, 3], a plausible K, the KITTI cam_to_ego."""
  height, width = data_cfg.image_hw
  images = jnp.zeros((batch, 2, height, width, 3), jnp.float32)
  K = jnp.array([[width, 0.0, (width - 1) / 2], [0.0, width, (height - 1) / 2], [0.0, 0.0, 1.0]],
                jnp.float32)
  cam_to_ego = jnp.asarray(poses.CAM_TO_EGO, jnp.float32)
  return images, jnp.broadcast_to(K, (batch, 3, 3)), jnp.broadcast_to(cam_to_ego, (batch, 4, 4))


def _init_fn(model_cfg: config_lib.ModelConfig, optimizer_cfg: config_lib.TrainConfig,
             data_cfg: config_lib.DataConfig) -> Callable[[jax.Array], TrainState]:
  model = build_model(model_cfg)
  tx = make_optimizer(optimizer_cfg)

  def init(rng: jax.Array) -> TrainState:
    params_rng, dropout_rng = jax.random.split(rng)
    variables = model.init({"params": params_rng, "dropout": dropout_rng},
                           *dummy_inputs(data_cfg), train=False)
    params = variables["params"]
    ema = jax.tree.map(jnp.copy, params) if optimizer_cfg.ema_decay > 0 else {}
    return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                      batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params),
                      ema_params=ema)

  return init


def _init_key(cfg: config_lib.Config) -> tuple:
  """The config parts the initial state depends on (hashable; the cache key of its compile)."""
  return (cfg.model, _optimizer_cfg(cfg.train),
          config_lib.DataConfig(image_hw=cfg.data.image_hw))


@functools.lru_cache(maxsize=16)
def _jitted_init(model_cfg, optimizer_cfg, data_cfg, mesh: Mesh):
  init = _init_fn(model_cfg, optimizer_cfg, data_cfg)
  abstract = jax.eval_shape(init, jax.random.key(0))
  return jax.jit(init, out_shardings=sharding_lib.replicated_like(abstract, mesh))


def init_rngs(seed: int) -> tuple[jax.Array, jax.Array]:
  """(init key, dropout base key) from `train.seed`; the train step folds the step into the latter."""
  init_rng, dropout_rng = jax.random.split(jax.random.key(seed))
  return init_rng, dropout_rng


def abstract_train_state(cfg: config_lib.Config, mesh: Mesh) -> TrainState:
  """The state's shapes/dtypes, each leaf carrying its (replicated) sharding on `mesh`."""
  abstract = jax.eval_shape(_init_fn(*_init_key(cfg)), jax.random.key(0))
  rep = sharding_lib.replicated(mesh)
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep), abstract)


def create_train_state(cfg: config_lib.Config, mesh: Mesh, rng: jax.Array) -> TrainState:
  """Initialises the state shape-first: `eval_shape` -> shardings -> `jit(init, out_shardings)`.

  Every leaf comes out replicated on `mesh` (all processes compute the same init from `rng`).
  With `model.encoder.pretrained`, the backbone's params and BN statistics are then replaced by
  the ImageNet weights (`bevodom_jax.pretrained`; torch is never imported here).
  """
  init = _jitted_init(*_init_key(cfg), mesh)
  state = init(sharding_lib.put_replicated(rng, mesh))
  if cfg.model.encoder.pretrained:
    from bevodom_jax import pretrained  # only runs that ask for weights read them

    state = pretrained.load_into_state(state, cfg.model.encoder, mesh)
  return state


# ---------------------------------------------------------------------------------------------
# Steps (pure bodies).


def _map_subtree(tree: dict, path: tuple[str, ...], fn: Callable[[Any], Any]) -> dict:
  """A copy of the nested dict `tree` with `tree[path[0]]...[path[-1]]` replaced by fn(it)."""
  head, *rest = path
  return dict(tree, **{head: _map_subtree(tree[head], tuple(rest), fn) if rest
                       else fn(tree[head])})


def train_step(state: TrainState, batch: Batch, rng: jax.Array, *, model, tx, loss_cfg,
               schedule, axis_name: str | None = None, ema_decay: float = 0.0,
               freeze_backbone_steps: int = 0, freeze_path: tuple[str, ...] = ("backbone",),
               chain_length: int = 1) -> tuple[TrainState, dict[str, jax.Array]]:
  """One optimiser update on `batch` (global under jit, device-local under shard_map).

  Args:
    state: the replicated `TrainState`.
    batch: `images f32[B, 2, H, W, 3]`, `K f32[B, 3, 3]`, `cam_to_ego f32[B, 4, 4]`,
      `rel_3dof f32[B, 3]` (other keys ignored; training batches have no padding).
    rng: the dropout base key; the step (and under shard_map the device index) is folded in.
    axis_name: None under jit; the mesh axis under shard_map (explicit pmean of grads/metrics).
    ema_decay: `train.ema_decay`; the average is kept only when the state holds one.
    freeze_backbone_steps: `train.freeze_backbone_steps`: zero updates of the params under
      `freeze_path` while `state.step` < it (the optimiser state still advances on its gradients).
    freeze_path: the frozen subtree, `pretrained.target(model.encoder)`: ("backbone",) for a
      ResNet, ("encoder", "trunk") for the compact encoder's Lite trunk.
    chain_length: `data.pair_chain_length`: the batch (per device) is chains of that many pairs
      sharing frames, each frame encoded once (`models.bevodom.chain_frames`).
  Returns:
    (new state, metrics): scalar global-batch means: `loss` and every loss term, `grad_norm`,
    `param_norm`, `lr` (the rate this update used), `finite` (loss and gradients finite).
  """
  rng = jax.random.fold_in(rng, state.step)
  if axis_name is not None:
    rng = jax.random.fold_in(rng, jax.lax.axis_index(axis_name))

  def loss_fn(params):
    variables = {"params": params, "batch_stats": state.batch_stats}
    (pose, aux), new_vars = model.apply(variables, batch["images"], batch["K"],
                                        batch["cam_to_ego"], train=True, rngs={"dropout": rng},
                                        mutable=["batch_stats"], chain_length=chain_length)
    pose = jax.tree.map(lambda x: x.astype(jnp.float32), pose)
    loss, terms = losses.pose_loss(pose, batch["rel_3dof"], loss_cfg)
    if model.cfg.decoder.refine and loss_cfg.refine_first_weight:
      first_pose = jax.tree.map(lambda x: x.astype(jnp.float32), aux["first_pose"])
      first_loss, first_terms = losses.pose_loss(first_pose, batch["rel_3dof"], loss_cfg)
      loss = loss + loss_cfg.refine_first_weight * first_loss
      terms = dict(terms, first_trans_err_m=first_terms["trans_err_m"],
                   first_yaw_err_deg=first_terms["yaw_err_deg"])
    if loss_cfg.flow_weight or loss_cfg.flow_weight_end:
      flow_loss, flow_terms = losses.correlation_flow_loss(
          aux["corr"], aux["corr_valid"], batch["rel_3dof"], model.cfg.lss,
          model.cfg.correlation.max_shift, loss_cfg)
      flow_weight = losses.flow_weight_at(state.step, loss_cfg)
      loss = loss + flow_weight * flow_loss
      terms = dict(terms, **flow_terms, flow_weight=flow_weight)
    if loss_cfg.flow_head_weight:
      if "flow" not in aux:
        raise ValueError("loss.flow_head_weight > 0 needs model.decoder.flow_head=true")
      head_loss, head_terms = losses.flow_head_loss(
          aux["flow"], aux["corr_valid"], batch["rel_3dof"], model.cfg.lss,
          model.cfg.correlation.max_shift)
      loss = loss + loss_cfg.flow_head_weight * head_loss
      terms = dict(terms, **head_terms)
    return loss, (terms, new_vars.get("batch_stats", {}))

  params = state.params
  if axis_name is not None:
    # Differentiate w.r.t. a device-varying copy: the gradient stays per device (no implicit
    # psum from the replicated->varying cast) and is averaged explicitly below.
    params = jax.lax.pcast(params, axis_name, to="varying")
  (loss, (terms, new_batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
  terms = dict(terms, loss=loss)
  if axis_name is not None:
    grads = jax.lax.pmean(grads, axis_name)
    terms = jax.lax.pmean(terms, axis_name)

  updates, new_opt_state = tx.update(grads, state.opt_state, state.params)
  if freeze_backbone_steps > 0:
    # Masked after Adam, not before: its moments keep tracking the backbone's gradients, so the
    # first unfrozen updates are the usual size (zeroed gradients would make them ~3x larger).
    frozen = state.step < freeze_backbone_steps
    updates = _map_subtree(updates, freeze_path, lambda tree: jax.tree.map(
        lambda u: jnp.where(frozen, 0.0, u).astype(u.dtype), tree))
  new_params = optax.apply_updates(state.params, updates)
  grad_norm = optax.tree.norm(grads)
  metrics = dict(terms)
  metrics.update(
      grad_norm=grad_norm, param_norm=optax.tree.norm(new_params), lr=schedule(state.step),
      finite=jnp.isfinite(terms["loss"]) & jnp.isfinite(grad_norm))
  new_ema = state.ema_params
  if state.ema_params:
    decay = jnp.minimum(ema_decay, (1.0 + state.step) / (10.0 + state.step))
    new_ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params,
                           new_params)
  new_state = TrainState(step=state.step + 1, params=new_params, batch_stats=new_batch_stats,
                         opt_state=new_opt_state, ema_params=new_ema)
  return new_state, metrics


def eval_step(state: TrainState, batch: Batch, *, model, loss_cfg,
              axis_name: str | None = None) -> tuple[dict, dict]:
  """Inference (BatchNorm running statistics, no dropout).

  Args:
    batch: as `train_step`, plus an optional `mask bool[B]` (False on eval padding).
  Returns:
    (pose {"xy": f32[B, 2], "cossin": f32[B, 2]} for the rows of `batch` (sharded like it),
    metrics: the loss terms as masked means over the GLOBAL batch, and `count` (real rows)).
  """
  variables = {"params": state.inference_params, "batch_stats": state.batch_stats}
  pose, _ = model.apply(variables, batch["images"], batch["K"], batch["cam_to_ego"], train=False)
  pose = jax.tree.map(lambda x: x.astype(jnp.float32), pose)
  mask = batch.get("mask")
  loss, terms = losses.pose_loss(pose, batch["rel_3dof"], loss_cfg, mask=mask)
  terms = dict(terms, loss=loss)
  rows = pose["xy"].shape[0]
  count = jnp.sum(mask.astype(jnp.float32)) if mask is not None else jnp.float32(rows)
  if axis_name is not None:
    # Local masked means -> global masked means: weight by the local count (a local mean over
    # zero rows is 0 in pose_loss, so empty shards add nothing).
    total = jax.lax.psum(count, axis_name)
    terms = jax.tree.map(lambda v: jax.lax.psum(v * count, axis_name) / jnp.maximum(total, 1.0),
                         terms)
    count = total
  return pose, dict(terms, count=count)


# ---------------------------------------------------------------------------------------------
# Jitted forms (cached: the same configs and mesh share one compiled step).

FORMS = ("jit", "shard_map")


@functools.lru_cache(maxsize=32)
def _jitted_train_step(model_cfg, loss_cfg, train_cfg, mesh: Mesh, form: str,
                       chain_length: int = 1):
  tx = make_optimizer(train_cfg)
  schedule = make_lr_schedule(train_cfg)
  freeze_path = ("backbone",)
  if train_cfg.freeze_backbone_steps:
    from bevodom_jax import pretrained  # no torch: only the layout of the pretrained parts
    try:
      freeze_path = pretrained.target(model_cfg.encoder)
    except pretrained.PretrainedError:
      raise ValueError("train.freeze_backbone_steps: needs a part that can start pretrained: a "
                       "ResNet backbone or model.encoder.compact_trunk=efficientnet_lite0 (got "
                       f"backbone {model_cfg.encoder.backbone!r}, compact_trunk "
                       f"{model_cfg.encoder.compact_trunk!r})") from None
  rep, dat = sharding_lib.replicated(mesh), sharding_lib.data_sharded(mesh)
  extra = dict(ema_decay=train_cfg.ema_decay,
               freeze_backbone_steps=train_cfg.freeze_backbone_steps, freeze_path=freeze_path,
               chain_length=chain_length)
  if form == "jit":
    body = functools.partial(train_step, model=build_model(model_cfg), tx=tx, loss_cfg=loss_cfg,
                             schedule=schedule, **extra)
  elif form == "shard_map":
    inner = functools.partial(train_step, model=build_model(model_cfg, sharding_lib.DATA_AXIS),
                              tx=tx, loss_cfg=loss_cfg, schedule=schedule,
                              axis_name=sharding_lib.DATA_AXIS, **extra)
    body = jax.shard_map(inner, mesh=mesh, in_specs=(P(), P(sharding_lib.DATA_AXIS), P()),
                         out_specs=(P(), P()))
  else:
    raise ValueError(f"train.step_form: expected one of {FORMS}, got {form!r}")
  return jax.jit(body, in_shardings=(rep, dat, rep), out_shardings=(rep, rep),
                 donate_argnums=(0,))


def make_train_step(cfg: config_lib.Config, mesh: Mesh, form: str | None = None):
  """`step(state, batch, rng) -> (state, metrics)`, jitted on `mesh`; `state` is donated.

  `form` defaults to `train.step_form`. `batch` must hold exactly the train keys
  (`select_batch(batch, TRAIN_KEYS)`).
  """
  form = form or cfg.train.step_form
  return _jitted_train_step(cfg.model, cfg.loss, _optimizer_cfg(cfg.train), mesh, form,
                            cfg.data.pair_chain_length)


@functools.lru_cache(maxsize=32)
def _jitted_eval_step(model_cfg, loss_cfg, mesh: Mesh, form: str):
  rep, dat = sharding_lib.replicated(mesh), sharding_lib.data_sharded(mesh)
  if form == "jit":
    body = functools.partial(eval_step, model=build_model(model_cfg), loss_cfg=loss_cfg)
  elif form == "shard_map":
    inner = functools.partial(eval_step, model=build_model(model_cfg, sharding_lib.DATA_AXIS),
                              loss_cfg=loss_cfg, axis_name=sharding_lib.DATA_AXIS)
    body = jax.shard_map(inner, mesh=mesh, in_specs=(P(), P(sharding_lib.DATA_AXIS)),
                         out_specs=(P(sharding_lib.DATA_AXIS), P()))
  else:
    raise ValueError(f"train.step_form: expected one of {FORMS}, got {form!r}")
  return jax.jit(body, in_shardings=(rep, dat), out_shardings=(dat, rep))


def make_eval_step(cfg: config_lib.Config, mesh: Mesh, form: str | None = None):
  """`step(state, batch) -> (pose, metrics)`, jitted on `mesh`; pose stays sharded on `'data'`.

  `form` defaults to `train.step_form`; the batch must split evenly over the mesh.
  """
  return _jitted_eval_step(cfg.model, cfg.loss, mesh, form or cfg.train.step_form)


def select_batch(batch: Batch, keys: tuple[str, ...]) -> Batch:
  missing = [k for k in keys if k not in batch and k != "mask"]
  if missing:
    raise KeyError(f"batch: missing field(s) {missing}; got {sorted(batch)} (DESIGN.md 'Batch "
                   "dict')")
  return {k: batch[k] for k in keys if k in batch}
