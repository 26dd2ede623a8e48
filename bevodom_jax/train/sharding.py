"""One mesh, `('data',)`: params and optimiser state replicated, batches sharded on axis 0.

The mesh uses `AxisType.Auto` (classic GSPMD propagation): the model code is written for
unsharded shapes and must not have to reason about sharding-in-types (jax 0.10 makes `Explicit`
the default of `jax.make_mesh`).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from bevodom_jax import config as config_lib

DATA_AXIS = "data"


def make_mesh(mesh_cfg: config_lib.MeshConfig, devices: list[jax.Device] | None = None) -> Mesh:
  """The 1-D `('data',)` mesh over `mesh_cfg.num_devices` devices (0: all, over all processes).

  With several processes, the mesh must span whole processes: every process keeps its local
  devices (`jax.local_devices()`) in the mesh, so it can feed its own slice of the batch.
  """
  devices = list(jax.devices() if devices is None else devices)
  n = mesh_cfg.num_devices or len(devices)
  if n < 1 or n > len(devices):
    raise ValueError(f"mesh.num_devices: expected 0 (all) or 1..{len(devices)}, got "
                     f"{mesh_cfg.num_devices} ({len(devices)} devices visible)")
  if jax.process_count() > 1 and n != len(devices):
    raise ValueError(f"mesh.num_devices={n}: with {jax.process_count()} processes the mesh must "
                     f"use all {len(devices)} devices (set mesh.num_devices=0)")
  return jax.make_mesh((n,), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,),
                       devices=devices[:n])


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def data_sharded(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis split over `'data'`; the other axes whole."""
  return NamedSharding(mesh, P(DATA_AXIS))


def replicated_like(tree: Any, mesh: Mesh) -> Any:
  """A replicated sharding for every leaf of `tree` (state, rng keys)."""
  return jax.tree.map(lambda _: replicated(mesh), tree)


def put_replicated(tree: Any, mesh: Mesh) -> Any:
  """Host values (NumPy, scalars, typed PRNG keys) -> arrays replicated on `mesh`.

  Works with several processes (`jax.device_put` only reaches addressable devices): every
  process passes the same values and contributes its local copies.
  """
  rep = replicated(mesh)

  def put(x):
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      impl = jax.random.key_impl(x)
      with jax.transfer_guard("allow"):
        data = np.asarray(jax.random.key_data(x))
      return _wrap_key(impl, rep)(put(data))
    with jax.transfer_guard("allow"):
      value = np.asarray(x)
      return jax.make_array_from_process_local_data(rep, value, value.shape)

  return jax.tree.map(put, tree)


@functools.lru_cache(maxsize=8)
def _wrap_key(impl, sharding: NamedSharding):
  return jax.jit(lambda data: jax.random.wrap_key_data(data, impl=impl), out_shardings=sharding)


def check_global_batch(global_batch: int, mesh: Mesh) -> int:
  """Returns the per-process batch; the global batch must split evenly over devices."""
  if global_batch % mesh.size:
    raise ValueError(f"train.batch_size={global_batch} must be a multiple of the number of "
                     f"devices in the mesh ({mesh.size})")
  return global_batch // jax.process_count()


def host_to_global(local_batch: dict[str, np.ndarray], mesh: Mesh,
                   global_batch: int | None = None) -> dict[str, jax.Array]:
  """Host arrays of this process (`[B / process_count, ...]`) -> global arrays sharded on axis 0.

  Each process passes its own slice of the global batch (process p holds rows
  `[p * B / P, (p + 1) * B / P)`); with one process this is `device_put` of the whole batch.
  """
  sharding = data_sharded(mesh)
  out = {}
  for name, value in local_batch.items():
    value = np.asarray(value)
    shape = None
    if global_batch is not None:
      if value.shape[0] * jax.process_count() != global_batch:
        raise ValueError(f"batch[{name!r}]: process-local leading size {value.shape[0]} x "
                         f"{jax.process_count()} processes != global batch {global_batch}")
      shape = (global_batch,) + value.shape[1:]
    # The explicit host->device copy of the loop (allowed under `jax_transfer_guard=disallow`;
    # with several processes it goes through `device_put` calls the guard would count as
    # implicit).
    with jax.transfer_guard_host_to_device("allow"):
      out[name] = jax.make_array_from_process_local_data(sharding, value, shape)
  return out
