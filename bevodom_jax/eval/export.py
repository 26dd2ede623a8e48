"""Params-only export for inference: a flat directory of `.npy` files plus `manifest.json`.

    <path>/manifest.json   {"format": "bevodom_jax-params", "version": 1, "config": {...},
                            "arrays": [{"key": "params/backbone/stem_conv/kernel",
                                        "file": "00000.npy", "shape": [...], "dtype": "float32",
                                        "sha256": "..."}, ...]}
    <path>/00000.npy ...   one array each, written with `allow_pickle=False`

The variables are `{"params": ..., "batch_stats": ...}` (no optimiser state, no step), fetched
from the (replicated) device arrays. Loading needs only NumPy (no JAX, no device, no pickle):
`load_params(path)` returns the nested dict of `np.ndarray`, ready for `model.apply` on a CPU.
Dtypes NumPy cannot store natively (bfloat16 ...) are stored as their raw unsigned bits and
viewed back through `ml_dtypes` on load. The directory is written under a temporary name and
renamed into place.
"""

from __future__ import annotations

import json
import os
import shutil
from typing import Any

import numpy as np

from bevodom_jax import io_utils

FORMAT = "bevodom_jax-params"
VERSION = 1
_NATIVE_KINDS = "biuf"  # bool, int, uint, float: stored as they are


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  if isinstance(tree, dict) or hasattr(tree, "items"):
    out = {}
    for key in sorted(tree):
      if "/" in str(key):
        raise ValueError(f"export: parameter name {key!r} contains '/'")
      out.update(_flatten(tree[key], f"{prefix}/{key}" if prefix else str(key)))
    return out
  return {prefix: tree}


def _unflatten(flat: dict[str, np.ndarray]) -> dict[str, Any]:
  out: dict[str, Any] = {}
  for key, value in flat.items():
    node = out
    *parents, leaf = key.split("/")
    for name in parents:
      node = node.setdefault(name, {})
    node[leaf] = value
  return out


def _variables_of(state: Any) -> dict[str, Any]:
  if hasattr(state, "params"):
    variables = {"params": state.inference_params}
    if getattr(state, "batch_stats", None):
      variables["batch_stats"] = state.batch_stats
    return variables
  if isinstance(state, dict) and "params" in state:
    return {k: v for k, v in state.items() if k in ("params", "batch_stats") and v}
  raise TypeError("export_params: expected a TrainState or a {'params', 'batch_stats'} dict, got "
                  f"{type(state).__name__}")


def export_params(state: Any, path: str | os.PathLike, *, config: dict[str, Any] | None = None
                  ) -> str | None:
  """Writes `state`'s params and batch_stats to the directory `path` (process 0 only).

  Returns the directory path on process 0, None on the other processes.
  """
  import jax

  variables = _variables_of(state)
  with jax.transfer_guard("allow"):
    host = jax.device_get(variables)  # replicated arrays: every process can read them
  if jax.process_index() != 0:
    return None
  path = os.path.abspath(os.fspath(path))
  tmp = f"{path}.tmp-{os.getpid()}"
  shutil.rmtree(tmp, ignore_errors=True)
  os.makedirs(tmp)
  arrays = []
  for i, (key, value) in enumerate(_flatten(host).items()):
    value = np.asarray(value)
    dtype = value.dtype
    stored = value if dtype.kind in _NATIVE_KINDS else value.view(f"uint{dtype.itemsize * 8}")
    name = f"{i:05d}.npy"
    np.save(os.path.join(tmp, name), np.ascontiguousarray(stored), allow_pickle=False)
    arrays.append({"key": key, "file": name, "shape": list(value.shape), "dtype": dtype.name,
                   "sha256": io_utils.sha256_file(os.path.join(tmp, name))})
  manifest = {"format": FORMAT, "version": VERSION, "arrays": arrays, "config": config or {}}
  with open(os.path.join(tmp, "manifest.json"), "w") as f:
    json.dump(manifest, f, indent=1)
  if os.path.exists(path):
    old = f"{path}.old-{os.getpid()}"
    os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
  else:
    os.replace(tmp, path)
  return path


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
  manifest_path = os.path.join(os.fspath(path), "manifest.json")
  if not os.path.exists(manifest_path):
    raise FileNotFoundError(f"{manifest_path}: no exported params here (export_params writes it)")
  with open(manifest_path) as f:
    manifest = json.load(f)
  if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
    raise ValueError(f"{manifest_path}: expected format {FORMAT!r} version {VERSION}, got "
                     f"{manifest.get('format')!r} version {manifest.get('version')!r}")
  return manifest


def load_params(path: str | os.PathLike, *, verify: bool = True) -> dict[str, Any]:
  """`{"params": ..., "batch_stats": ...}` of `np.ndarray` from an `export_params` directory."""
  path = os.fspath(path)
  manifest = load_manifest(path)
  flat = {}
  for entry in manifest["arrays"]:
    file = os.path.join(path, entry["file"])
    if verify and io_utils.sha256_file(file) != entry["sha256"]:
      raise ValueError(f"{file}: sha256 mismatch for {entry['key']!r} (damaged export)")
    value = np.load(file, allow_pickle=False)
    dtype_name = entry["dtype"]
    if value.dtype.name != dtype_name:
      import ml_dtypes  # a JAX dependency; only needed for bfloat16 & co.

      value = value.view(np.dtype(getattr(ml_dtypes, dtype_name)))
    if list(value.shape) != entry["shape"]:
      raise ValueError(f"{file}: shape {value.shape} != manifest {entry['shape']} for "
                       f"{entry['key']!r}")
    flat[entry["key"]] = value
  return _unflatten(flat)
