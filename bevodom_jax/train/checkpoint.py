"""Checkpoints: the only module that touches orbax.

Layout: `<workdir>/checkpoints/<step>/{state,config,meta}` written by one
`orbax.checkpoint.CheckpointManager` (async, `max_to_keep`, `save_interval_steps`):
- `state`: the `TrainState` pytree (`StandardSave`); restored into the abstract state of the
  CURRENT mesh (`StandardRestore(abstract_state)` whose leaves carry shardings), so a checkpoint
  written on 8 devices restores on 1 and vice versa.
- `config`: the resolved config as a dict (`JsonSave`).
- `meta`: step, data-manifest hash, data position, rng seed, and `state_checksum` (`JsonSave`).

`state_checksum` is a per-leaf integer checksum of the raw bits (exact integer sums, so it does
not depend on the device layout) computed on device before saving and re-computed after restore:
a damaged checkpoint whose files still decode is caught too. A checkpoint that fails to read or
to verify is skipped with a warning and the previous one is used. A checkpoint whose arrays do not
fit the current model (different shapes or tree) raises `CheckpointMismatchError`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

logger = logging.getLogger(__name__)

ITEMS = ("state", "config", "meta")


class CheckpointMismatchError(ValueError):
  """The checkpoint's arrays do not fit the model built from the current config."""


class CheckpointDamagedError(RuntimeError):
  """No readable, verified checkpoint is left in the directory."""


@dataclasses.dataclass
class Restored:
  step: int
  state: Any
  config: dict[str, Any]
  meta: dict[str, Any]
  skipped: list[int]  # damaged steps that were passed over (newest first)


# ---------------------------------------------------------------------------------------------
# Checksums.


def _leaf_checksum(x: jax.Array) -> jax.Array:
  """u32[] = sum_i bits(x)_i * (2 i + 1) mod 2^32: exact, so independent of reduction order."""
  x = jnp.ravel(x)
  if x.dtype == jnp.bool_:
    bits = x.astype(jnp.uint32)
  else:
    width = jnp.dtype(x.dtype).itemsize * 8
    if width not in (8, 16, 32, 64):
      raise TypeError(f"checksum: unsupported dtype {x.dtype}")
    raw = jax.lax.bitcast_convert_type(x, jnp.dtype(f"uint{width}"))
    if width == 64:
      raw = (raw >> 32).astype(jnp.uint32) ^ raw.astype(jnp.uint32)
    bits = raw.astype(jnp.uint32)
  weights = jnp.arange(bits.shape[0], dtype=jnp.uint32) * jnp.uint32(2) + jnp.uint32(1)
  return jnp.sum(bits * weights, dtype=jnp.uint32)


@jax.jit
def _tree_checksums(tree: Any) -> list[jax.Array]:
  return [_leaf_checksum(x) for x in jax.tree.leaves(tree)]


def state_checksum(state: Any) -> list[int]:
  """Per-leaf u32 checksums of `state` (device-side; only the scalars travel to the host)."""
  with jax.transfer_guard("allow"):
    return [int(v) for v in jax.device_get(_tree_checksums(state))]


# ---------------------------------------------------------------------------------------------
# Tree comparison.


def _path_name(path: tuple[Any, ...]) -> str:
  """A key path in orbax's naming: `params.encoder.conv.kernel`, `opt_state.1.0.mu...`."""
  parts = []
  for key in path:
    if isinstance(key, jax.tree_util.DictKey):
      parts.append(str(key.key))
    elif isinstance(key, jax.tree_util.GetAttrKey):
      parts.append(key.name)
    elif isinstance(key, jax.tree_util.SequenceKey):
      parts.append(str(key.idx))
    elif isinstance(key, jax.tree_util.FlattenedIndexKey):
      parts.append(str(key.key))
    else:
      parts.append(str(key))
  return ".".join(parts)


def _abstract_shapes(abstract_state: Any) -> dict[str, tuple[tuple[int, ...], str]]:
  flat, _ = jax.tree_util.tree_flatten_with_path(abstract_state)
  return {_path_name(p): (tuple(x.shape), str(x.dtype)) for p, x in flat}


def _stored_shapes(tree_metadata: Any) -> dict[str, tuple[tuple[int, ...], str]]:
  leaves = jax.tree.leaves(tree_metadata, is_leaf=lambda x: hasattr(x, "shape") and hasattr(
      x, "name"))
  return {m.name: (tuple(m.shape), str(np.dtype(m.dtype))) for m in leaves if hasattr(m, "name")}


def _flatten_dict(d: Any, prefix: str = "") -> dict[str, Any]:
  if not isinstance(d, dict):
    return {prefix: d}
  out = {}
  for k, v in d.items():
    out.update(_flatten_dict(v, f"{prefix}.{k}" if prefix else str(k)))
  return out


def config_diff(saved: dict[str, Any], current: dict[str, Any], section: str = "model") -> list[str]:
  """`key: saved -> current` for every leaf of `section` that differs."""
  a = _flatten_dict(saved.get(section, {}), section)
  b = _flatten_dict(current.get(section, {}), section)
  return [f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}"
          for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def check_compatible(stored: dict[str, tuple], expected: dict[str, tuple], *, where: str,
                     saved_config: dict[str, Any] | None, current_config: dict[str, Any] | None
                     ) -> None:
  """Raises `CheckpointMismatchError` naming the first differing arrays and config keys."""
  problems = []
  missing = sorted(set(expected) - set(stored))
  extra = sorted(set(stored) - set(expected))
  if missing:
    problems.append(f"{len(missing)} array(s) the model needs are not in the checkpoint, e.g. "
                    f"{missing[:3]}")
  if extra:
    problems.append(f"{len(extra)} array(s) in the checkpoint are not in the model, e.g. "
                    f"{extra[:3]}")
  shape_diff = [f"{k}: checkpoint {stored[k][0]} vs model {expected[k][0]}"
                for k in sorted(set(stored) & set(expected)) if stored[k][0] != expected[k][0]]
  if shape_diff:
    problems.append(f"{len(shape_diff)} array(s) differ in shape, e.g. " + "; ".join(shape_diff[:3]))
  if not problems:
    return
  hint = ""
  if saved_config is not None and current_config is not None:
    diff = config_diff(saved_config, current_config)
    if diff:
      hint = " Model config keys that differ (checkpoint -> current): " + "; ".join(diff[:8])
  raise CheckpointMismatchError(
      f"checkpoint {where} does not fit the model of the current config: " + "; ".join(problems)
      + "." + hint + " Use a fresh workdir or the checkpoint's config.")


# ---------------------------------------------------------------------------------------------
# Manager.


_HANDLER_REGISTERED = False


def _register_array_handler() -> None:
  """jax.Array saving without replica-parallel slicing.

  orbax's default splits every replicated array into one slice per replica, and each distinct
  slice shape costs a small jit compile on the first save (~10 s for this model's ~130 arrays on
  8 CPU devices); our state is small and fully replicated, so one replica writes it whole.
  """
  global _HANDLER_REGISTERED
  if not _HANDLER_REGISTERED:
    ocp.type_handlers.register_type_handler(
        jax.Array, ocp.type_handlers.ArrayHandler(use_replica_parallel=False), override=True)
    _HANDLER_REGISTERED = True


class Checkpointer:
  """`CheckpointManager` over `directory` with the state/config/meta composite."""

  def __init__(self, directory: str | os.PathLike, *, save_every: int, keep: int,
               async_save: bool = True):
    if save_every < 1:
      raise ValueError(f"train.checkpoint_every: expected >= 1, got {save_every}")
    if keep < 1:
      raise ValueError(f"train.keep_checkpoints: expected >= 1, got {keep}")
    _register_array_handler()
    self.directory = os.path.abspath(os.fspath(directory))
    # Every `save_every` steps, no extra save of the first step (orbax's default policy adds one);
    # the final step is saved with `force=True`.
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=True, enable_async_checkpointing=async_save,
        save_decision_policy=ocp.checkpoint_managers.FixedIntervalPolicy(save_every))
    handlers = {"state": ocp.StandardCheckpointHandler(), "config": ocp.JsonCheckpointHandler(),
                "meta": ocp.JsonCheckpointHandler()}
    self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

  def should_save(self, step: int) -> bool:
    return self._manager.should_save(step)

  def all_steps(self) -> list[int]:
    return sorted(self._manager.all_steps())

  def latest_step(self) -> int | None:
    return self._manager.latest_step()

  def save(self, step: int, state: Any, config: dict[str, Any], meta: dict[str, Any], *,
           force: bool = False) -> bool:
    """Starts an (async) save of `state` at `step`; returns whether a save was started.

    The arrays are copied to host before this returns, so `state` may be donated afterwards.
    """
    meta = dict(meta, step=int(step), state_checksum=state_checksum(state))
    args = ocp.args.Composite(state=ocp.args.StandardSave(state),
                              config=ocp.args.JsonSave(config), meta=ocp.args.JsonSave(meta))
    with jax.transfer_guard("allow"):
      return self._manager.save(step, args=args, force=force)

  def wait_until_finished(self) -> None:
    self._manager.wait_until_finished()

  def close(self) -> None:
    self._manager.wait_until_finished()
    self._manager.close()

  def restore_latest(self, abstract_state: Any, current_config: dict[str, Any] | None = None
                     ) -> Restored | None:
    """Restores the newest readable checkpoint into `abstract_state`'s shapes and shardings.

    Returns None when the directory holds no checkpoint. Damaged checkpoints are skipped with a
    warning; `CheckpointDamagedError` if all are damaged; `CheckpointMismatchError` if the newest
    readable one does not fit the model.
    """
    steps = sorted(self._manager.all_steps(), reverse=True)
    if not steps:
      return None
    expected = _abstract_shapes(abstract_state)
    skipped: list[int] = []
    errors: list[str] = []
    for step in steps:
      where = os.path.join(self.directory, str(step))
      try:
        with jax.transfer_guard("allow"):
          restored = self._restore_step(step, abstract_state, expected, where, current_config)
      except CheckpointMismatchError:
        raise
      except Exception as e:  # noqa: BLE001 -- any read/verify failure means "damaged"
        msg = f"checkpoint {where} is damaged or incomplete ({type(e).__name__}: {e})"
        errors.append(msg)
        skipped.append(step)
        warnings.warn(msg + "; falling back to the previous checkpoint", RuntimeWarning,
                      stacklevel=2)
        logger.warning("%s; falling back to the previous checkpoint", msg)
        continue
      restored.skipped = skipped
      return restored
    raise CheckpointDamagedError(f"no readable checkpoint in {self.directory}: " +
                                 " | ".join(errors))

  def restore_step(self, step: int, abstract_state: Any,
                   current_config: dict[str, Any] | None = None) -> Restored:
    """Restores checkpoint `step` (no fallback: a damaged one raises `CheckpointDamagedError`)."""
    if step not in self._manager.all_steps():
      raise CheckpointDamagedError(f"no checkpoint for step {step} in {self.directory} (have "
                                   f"{sorted(self._manager.all_steps())})")
    where = os.path.join(self.directory, str(step))
    try:
      with jax.transfer_guard("allow"):
        return self._restore_step(step, abstract_state, _abstract_shapes(abstract_state), where,
                                  current_config)
    except CheckpointMismatchError:
      raise
    except Exception as e:  # noqa: BLE001
      raise CheckpointDamagedError(f"checkpoint {where} is damaged or incomplete "
                                   f"({type(e).__name__}: {e})") from e

  def _restore_step(self, step: int, abstract_state: Any, expected: dict[str, tuple],
                    where: str, current_config: dict[str, Any] | None) -> Restored:
    small = self._manager.restore(step, args=ocp.args.Composite(
        config=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()))
    saved_config, meta = dict(small["config"]), dict(small["meta"])
    stored = _stored_shapes(self._manager.item_metadata(step)["state"].tree)
    check_compatible(stored, expected, where=where, saved_config=saved_config,
                     current_config=current_config)
    out = self._manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state)))
    state = out["state"]
    checksum = state_checksum(state)
    if "state_checksum" not in meta:
      raise ValueError("meta has no state_checksum")
    if checksum != list(meta["state_checksum"]):
      bad = [i for i, (a, b) in enumerate(zip(checksum, meta["state_checksum"])) if a != b]
      raise ValueError(f"state checksum mismatch in {len(bad)} array(s) (first leaf #{bad[:1]})")
    if int(meta.get("step", step)) != step:
      raise ValueError(f"meta.step={meta.get('step')} but the directory is step {step}")
    return Restored(step=step, state=state, config=saved_config, meta=meta, skipped=[])
