"""Ahead-of-time compile and timing helpers for `python -m experiments.benchmark`.

Everything is timed the same way (`compile_aot`, `time_calls`):
  1. `jax.jit(fn).lower(*args).compile()`, lowering and compiling timed on their own;
     `cost_analysis()` (FLOPs, bytes accessed) and `memory_analysis()` (peak bytes) of the result;
  2. warm-up calls, then timed calls, each ended with `jax.block_until_ready`, until a time
     budget is spent (at least `min_iters`); median and p90 of the per-call wall time.
Calls run under `jax.transfer_guard("disallow")`: every input is put on the device first.

The machine's limits are measured in the same process (`measure_gemm`, `measure_bandwidth`) and
every row is placed against them (`roofline`): the bound time is max(FLOPs / GEMM FLOP/s, bytes
that must move / bandwidth) and the row's fraction is bound / measured. The bytes that must move
are the inputs and outputs of the function, each touched once.

Kernel variants (lift-splat `LSSConfig.splat`, correlation `impl=`) are parity-checked against the
NumPy twins in `bevodom_jax/reference/` before they are timed; a variant that fails is reported and
not timed. Model stages are `BEVOdom`'s own stage methods (encode, to_bev, correlate, decode,
and refine where `model.decoder.refine` is set, which its `__call__` composes) on their parts of
the model's variables, and their composition is checked against the full model
(`check_stage_composition`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import platform
import time
from typing import Any, Callable, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

import bevodom_jax
from bevodom_jax import allocator as allocator_lib
from bevodom_jax import config as config_lib
from bevodom_jax import correlation as correlation_lib
from bevodom_jax import geometry, lss, models, poses
from bevodom_jax import lowering as lowering_lib
from bevodom_jax.eval import predict as predict_lib
from bevodom_jax.reference import correlation as ref_corr
from bevodom_jax.reference import lss as ref_lss
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib

TCMALLOC_PATH = "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4"
K_KITTI = np.array([[718.856, 0.0, 607.19], [0.0, 718.856, 185.22], [0.0, 0.0, 1.0]])
KITTI_HW = (376, 1241)
GIB = 2.0**30


# ---------------------------------------------------------------------------------------------
# Compile and time.


@dataclasses.dataclass
class CompiledFn:
  """An AOT-compiled executable and what XLA says about it."""

  executable: Any
  lower_s: float
  compile_s: float
  flops: float | None
  bytes_accessed: float | None
  memory: dict[str, int]
  # With `taken_branch`: cost_analysis() FLOPs of the compiled program (all lax.cond branches).
  flops_all_cond_branches: float | None = None

  def __call__(self, *args):
    return self.executable(*args)


def cost_numbers(compiled) -> tuple[float | None, float | None]:
  """(FLOPs, bytes accessed) from `compiled.cost_analysis()`; None where XLA gives none."""
  try:
    cost = compiled.cost_analysis()
  except Exception:  # Some backends do not implement it.
    return None, None
  if isinstance(cost, (list, tuple)):  # Older jax: one dict per program.
    cost = cost[0] if cost else None
  if not cost:
    return None, None
  flops = cost.get("flops")
  bytes_accessed = cost.get("bytes accessed")
  return (float(flops) if flops is not None and flops >= 0 else None,
          float(bytes_accessed) if bytes_accessed is not None and bytes_accessed >= 0 else None)


def memory_numbers(compiled) -> dict[str, int]:
  """Sizes from `compiled.memory_analysis()`, plus `peak_bytes`.

  `peak_bytes` = arguments + outputs + temporaries - aliased (donated) bytes: the device memory
  the executable holds while it runs (the temporaries are XLA's buffer assignment, reuse
  included). XLA's own `peak_memory_in_bytes` is kept as `xla_peak_bytes`; on CPU (jax 0.10.2) it
  reports about the argument size only (0.85 GB for the paper train step whose temporaries are
  40 GB), so it is not used.
  """
  try:
    stats = compiled.memory_analysis()
  except Exception:
    return {}
  if stats is None:
    return {}
  names = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
           "temp_size_in_bytes", "generated_code_size_in_bytes")
  out = {name: int(getattr(stats, name, 0) or 0) for name in names}
  out["peak_bytes"] = (out["argument_size_in_bytes"] + out["output_size_in_bytes"]
                       + out["temp_size_in_bytes"] - out["alias_size_in_bytes"])
  out["xla_peak_bytes"] = int(getattr(stats, "peak_memory_in_bytes", 0) or 0)
  return out


def compile_aot(fn: Callable, *args, jitted: bool = False, taken_branch: bool = False,
                **jit_kwargs) -> CompiledFn:
  """`jax.jit(fn, **jit_kwargs).lower(*args).compile()` with lowering and compile timed.

  `args` may be arrays or `jax.ShapeDtypeStruct`s (shape-only compile). `jitted=True`: `fn` is
  already a `jax.jit` object (e.g. the train step with its shardings). `taken_branch=True`: the
  program's "columns" splat takes its fast branch on these inputs; count FLOPs of that branch
  only (`columns_fast_branch_flops`).
  """
  wrapped = fn if jitted else jax.jit(fn, **jit_kwargs)
  start = time.perf_counter()
  lowered = wrapped.lower(*args)
  lowered_at = time.perf_counter()
  compiled = lowered.compile()
  compiled_at = time.perf_counter()
  flops, bytes_accessed = cost_numbers(compiled)
  all_branches = None
  if taken_branch:
    all_branches, flops = flops, columns_fast_branch_flops(fn, *args, jitted=jitted, **jit_kwargs)
  return CompiledFn(compiled, lowered_at - start, compiled_at - lowered_at, flops, bytes_accessed,
                    memory_numbers(compiled), all_branches)


def columns_fast_branch_flops(fn: Callable, *args, jitted: bool = False,
                              **jit_kwargs) -> float | None:
  """FLOPs of `fn(*args)` with the "columns" splat's fast branch alone.

  `cost_analysis()` adds up both branches of a `lax.cond`, so a program with the "columns" splat
  would be charged the "matmul" branch's dense GEMM as well (144 % of the GEMM bound at the paper
  shape). This lowers the program with the fast branch in place of the cond and takes the HLO
  cost analysis of the lowering (within 1 % of the compiled one on the "matmul" splat).
  """
  with lss.columns_fast_branch_only():
    wrapped = fn if jitted else jax.jit(fn, **jit_kwargs)
    try:
      cost = wrapped.lower(*args).cost_analysis()
    except Exception:
      return None
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  flops = (cost or {}).get("flops")
  return float(flops) if flops is not None and flops >= 0 else None


def time_calls(call: Callable[[], Any], *, budget_s: float = 2.0, min_iters: int = 3,
               max_iters: int = 50, warmup: int = 1) -> dict[str, Any]:
  """Times `call()` (blocked on its result) after `warmup` untimed calls.

  Iterates until `budget_s` of timed calls is spent, at least `min_iters` (2 when one warm-up
  call alone took longer than the budget) and at most `max_iters` times.
  Returns {median_s, p90_s, min_s, iterations, times_s}.
  """
  warm_s = 0.0
  for _ in range(warmup):
    start = time.perf_counter()
    jax.block_until_ready(call())
    warm_s = time.perf_counter() - start
  if warmup and warm_s > budget_s:
    min_iters = min(min_iters, 2)
  times = []
  spent = 0.0
  while len(times) < max_iters and (len(times) < min_iters or spent < budget_s):
    start = time.perf_counter()
    jax.block_until_ready(call())
    times.append(time.perf_counter() - start)
    spent += times[-1]
  times_arr = np.asarray(times)
  return {"median_s": float(np.median(times_arr)), "p90_s": float(np.percentile(times_arr, 90)),
          "min_s": float(times_arr.min()), "iterations": len(times),
          "times_s": [round(t, 6) for t in times]}


def nbytes(tree: Any) -> int:
  """Total bytes of the arrays (or ShapeDtypeStructs) in `tree`."""
  return int(sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))


def timed_row(name: str, compiled: CompiledFn, fn: Callable, args: Sequence[Any], *,
              budget_s: float, must_bytes: int | None = None) -> dict[str, Any]:
  """Times an AOT-compiled `fn(*args)` and returns one result row.

  `must_bytes`: the bytes the function must move at least; default inputs + outputs.
  """
  out_shapes = jax.eval_shape(fn, *args)
  with jax.transfer_guard("disallow"):
    timing = time_calls(lambda: compiled(*args), budget_s=budget_s)
  row = {"name": name, "lower_s": compiled.lower_s, "compile_s": compiled.compile_s,
         "flops": compiled.flops, "bytes_accessed": compiled.bytes_accessed,
         "must_bytes": must_bytes if must_bytes is not None else nbytes(args) + nbytes(out_shapes),
         "peak_bytes": compiled.memory.get("peak_bytes")}
  if compiled.flops_all_cond_branches is not None:
    row["flops_all_cond_branches"] = compiled.flops_all_cond_branches
  row.update(timing)
  return row


def benchmark_fn(name: str, fn: Callable, args: Sequence[Any], *, budget_s: float,
                 must_bytes: int | None = None, taken_branch: bool = False,
                 **jit_kwargs) -> dict[str, Any]:
  """AOT-compiles `fn(*args)` (`jit_kwargs` to `jax.jit`), times it, returns one result row."""
  compiled = compile_aot(fn, *args, taken_branch=taken_branch, **jit_kwargs)
  return timed_row(name, compiled, fn, args, budget_s=budget_s, must_bytes=must_bytes)


def fwd_bwd(fn: Callable, argnums: Sequence[int]) -> Callable:
  """`(*args, cotangent) -> (fn(*args), grads w.r.t. args[argnums])`: one training-style pass."""

  def run(*args_and_cotangent):
    *args, cotangent = args_and_cotangent

    def of_diff(*diff):
      full = list(args)
      for index, value in zip(argnums, diff):
        full[index] = value
      return fn(*full)

    out, vjp = jax.vjp(of_diff, *[args[i] for i in argnums])
    return out, vjp(cotangent)

  return run


# ---------------------------------------------------------------------------------------------
# Limits of the machine.


def measure_gemm(sizes: Sequence[int], *, budget_s: float = 1.5, device=None) -> dict[str, Any]:
  """fp32 GEMM FLOP/s, `[n, n] @ [n, n]` at each size; the best median is the bound.

  Default precision (on GPUs that may be TF32, as the model's matmuls).
  """
  device = device or jax.devices()[0]
  per_size = []
  for n in sizes:
    keys = jax.random.split(jax.random.key(n))
    a = jax.device_put(jax.random.normal(keys[0], (n, n), jnp.float32), device)
    b = jax.device_put(jax.random.normal(keys[1], (n, n), jnp.float32), device)
    compiled = compile_aot(jnp.matmul, a, b)
    with jax.transfer_guard("disallow"):
      timing = time_calls(lambda: compiled(a, b), budget_s=budget_s)
    per_size.append({"n": n, "flop_per_s": 2.0 * n**3 / timing["median_s"],
                     "median_s": timing["median_s"], "iterations": timing["iterations"]})
  best = max(per_size, key=lambda r: r["flop_per_s"])
  return {"flop_per_s": best["flop_per_s"], "n": best["n"], "per_size": per_size}


def measure_bandwidth(num_bytes: int, *, budget_s: float = 1.5, device=None) -> dict[str, Any]:
  """Memory bandwidth: a copy of `num_bytes` into a donated buffer (read + write counted).

  `dynamic_update_slice` of the whole source into the donated destination: XLA writes in place
  (checked: the output keeps the destination's buffer), so no allocation or page faults are timed.
  """
  device = device or jax.devices()[0]
  count = num_bytes // 4
  source = jax.device_put(jnp.arange(count, dtype=jnp.float32), device)
  destination = jax.device_put(jnp.zeros((count,), jnp.float32), device)
  copy = lambda dst, src: jax.lax.dynamic_update_slice(dst, src, (0,))
  compiled = compile_aot(copy, destination, source, donate_argnums=0)
  state = {"dst": compiled(destination, source)}
  first_pointer = _buffer_pointer(state["dst"])

  def call():
    state["dst"] = compiled(state["dst"], source)
    return state["dst"]

  with jax.transfer_guard("disallow"):
    timing = time_calls(call, budget_s=budget_s)
  in_place = first_pointer is not None and first_pointer == _buffer_pointer(state["dst"])
  ok = bool(np.asarray(jax.device_get(state["dst"][-1:]))[0] == count - 1)
  return {"bytes_per_s": 2.0 * count * 4 / timing["median_s"], "bytes": count * 4,
          "median_s": timing["median_s"], "iterations": timing["iterations"],
          "in_place": in_place, "copy_correct": ok}


def _buffer_pointer(x) -> int | None:
  try:
    return x.unsafe_buffer_pointer()
  except Exception:
    return None


def roofline(row: dict[str, Any], limits: dict[str, Any]) -> dict[str, Any]:
  """Adds `bound` ("compute"/"memory"), `bound_s` and `fraction_of_bound` to a timed row.

  Compute-bound (FLOPs / GEMM FLOP/s larger): fraction = achieved FLOP/s over GEMM FLOP/s.
  Memory-bound: fraction = (bytes that must move / bandwidth) over the measured time.
  """
  peak, bandwidth = limits["gemm"]["flop_per_s"], limits["bandwidth"]["bytes_per_s"]
  compute_s = (row.get("flops") or 0.0) / peak
  memory_s = (row.get("must_bytes") or 0.0) / bandwidth
  bound_s = max(compute_s, memory_s)
  row = dict(row)
  row["bound"] = "compute" if compute_s >= memory_s else "memory"
  row["bound_s"] = bound_s
  row["fraction_of_bound"] = bound_s / row["median_s"] if row.get("median_s") else None
  if row.get("flops"):
    row["flop_per_s"] = row["flops"] / row["median_s"]
    row["fraction_of_gemm"] = row["flop_per_s"] / peak
  return row


# ---------------------------------------------------------------------------------------------
# Inputs.


def cameras(batch: int, image_hw: tuple[int, int], *, seed: int = 0) -> tuple[np.ndarray, ...]:
  """KITTI-like K f32[B, 3, 3] (resized to `image_hw`, principal points jittered per image, so
  the geometry differs per image) and the KITTI cam_to_ego f32[B, 4, 4]."""
  rng = np.random.default_rng(seed)
  K = np.repeat(geometry.resize_intrinsics(K_KITTI, KITTI_HW, image_hw)[None], batch, 0)
  K[:, 0, 2] += 0.37 + rng.uniform(-2.0, 2.0, batch)  # off the 0.8 m borders (DESIGN.md, BEV)
  K[:, 1, 2] += rng.uniform(-2.0, 2.0, batch)
  cam_to_ego = np.repeat(np.asarray(poses.CAM_TO_EGO, np.float32)[None], batch, 0)
  return K.astype(np.float32), cam_to_ego


def lift_splat_inputs(lss_cfg, image_hw, stride, num_images, channels, *, seed=0):
  """(depth_probs f32[B, h, w, D] (softmax of random logits), context f32[B, h, w, C], K,
  cam_to_ego)."""
  h, w = geometry.feature_hw(image_hw, stride)
  rng = np.random.default_rng(seed)
  logits = rng.standard_normal((num_images, h, w, lss_cfg.num_depth_bins)).astype(np.float32)
  probs = np.exp(logits - logits.max(-1, keepdims=True))
  probs = (probs / probs.sum(-1, keepdims=True)).astype(np.float32)
  context = rng.standard_normal((num_images, h, w, channels)).astype(np.float32)
  return (probs, context) + cameras(num_images, image_hw, seed=seed + 1)


# ---------------------------------------------------------------------------------------------
# Lift-splat variants.


def _lift_splat_fn(lss_cfg, image_hw, stride, halo):
  return functools.partial(lss.lift_splat, image_hw=image_hw, stride=stride, lss_cfg=lss_cfg,
                           halo=halo)


def lift_splat_parity(lss_cfg, image_hw, stride, halo, *, channels=4, rows=(8, 16),
                      atol=1e-4, rtol=1e-5) -> dict[str, dict[str, Any]]:
  """Every `lss.SPLATS` variant under jit against the NumPy twin, on a band of feature rows.

  The twin loops over points in Python, so it sees the rows [rows[0], rows[1]) of the real
  geometry (K's cy shifted by stride * rows[0]: the same rays) for 2 images.
  Returns {splat: {"ok", "max_abs_err", "closest_m"}}.
  """
  h, w = geometry.feature_hw(image_hw, stride)
  first, last = min(rows[0], h // 2), min(rows[1], h)
  band_hw = ((last - first) * stride, image_hw[1])
  probs, context, K, cam_to_ego = lift_splat_inputs(lss_cfg, image_hw, stride, 2, channels, seed=7)
  probs, context = probs[:, first:last], context[:, first:last]
  K = K.copy()
  K[:, 1, 2] -= stride * first
  want, closest = ref_lss.lift_splat(probs, context, K, cam_to_ego, band_hw, stride, lss_cfg, halo)
  occupied = int(np.count_nonzero(np.abs(want).sum(-1)))
  results = {}
  for splat in lss.SPLATS:
    fn = jax.jit(_lift_splat_fn(dataclasses.replace(lss_cfg, splat=splat), band_hw, stride, halo))
    got = np.asarray(fn(probs, context, K, cam_to_ego), np.float64)
    err = float(np.max(np.abs(got - want)))
    # closest: no point within float32 rounding of a cell border (ties are unspecified).
    ok = bool(np.allclose(got, want, rtol=rtol, atol=atol)) and closest > 1e-5 and occupied > 0
    results[splat] = {"ok": ok, "max_abs_err": err, "closest_m": float(closest),
                      "occupied_cells": occupied, "rows": [first, last]}
  return results


def bench_lift_splat(lss_cfg, image_hw, stride, *, num_images, channels, halo, budget_s,
                     parity: dict[str, dict] | None = None, cross_atol=2e-4) -> list[dict]:
  """Forward and forward + backward of every splat variant at one shape.

  Before timing, every variant's forward and gradients at this shape are compared with
  "segment_sum" (the plain formulation; itself checked against the twin in `parity`).
  """
  probs, context, K, cam_to_ego = (jnp.asarray(x) for x in lift_splat_inputs(
      lss_cfg, image_hw, stride, num_images, channels))
  _, _, win_x, win_y = lss.bev_window(lss_cfg, halo)
  cotangent = jnp.asarray(np.random.default_rng(3).standard_normal(
      (num_images, win_x, win_y, channels)).astype(np.float32))
  h, w = geometry.feature_hw(image_hw, stride)
  lifted_bytes = num_images * lss_cfg.num_depth_bins * h * w * channels * 4
  fns = {s: _lift_splat_fn(dataclasses.replace(lss_cfg, splat=s), image_hw, stride, halo)
         for s in lss.SPLATS}
  args = (probs, context, K, cam_to_ego)
  ids = lss.bev_cell_ids(K, cam_to_ego, image_hw=image_hw, stride=stride, lss_cfg=lss_cfg,
                         halo=halo)
  invariant, _ = lss.row_invariant_cells(ids, win_x * win_y)
  base = None
  rows = []
  for splat in ("segment_sum",) + tuple(s for s in lss.SPLATS if s != "segment_sum"):
    fn = fns[splat]
    both = fwd_bwd(fn, (0, 1))
    fast = splat == "columns" and bool(invariant)  # count the branch that runs
    compiled = {"fwd": compile_aot(fn, *args, taken_branch=fast),
                "fwd+bwd": compile_aot(both, *args, cotangent, taken_branch=fast)}
    outputs = jax.tree.map(lambda x: np.asarray(x, np.float64),
                           compiled["fwd+bwd"](*args, cotangent))
    if base is None:
      base = outputs
    errors = [float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))
              for a, b in zip(jax.tree.leaves(outputs), jax.tree.leaves(base))]
    twin_ok = parity is None or parity.get(splat, {}).get("ok", False)
    ok = twin_ok and max(errors) <= cross_atol
    common = {"kernel": "lift_splat", "variant": splat, "parity_ok": ok,
              "parity_twin": None if parity is None else parity.get(splat),
              "cross_check_rel_err": max(errors), "lifted_bytes": lifted_bytes,
              "row_invariant_cells": bool(invariant),
              "shape": f"B={num_images} C={channels} D={lss_cfg.num_depth_bins} {h}x{w} -> "
                       f"{win_x}x{win_y} (grid {lss_cfg.grid_shape[0]}x{lss_cfg.grid_shape[1]},"
                       f" crop + halo {halo})"}
    for mode, f, a in (("fwd", fn, args), ("fwd+bwd", both, args + (cotangent,))):
      name = f"lift_splat[{splat}] {mode}"
      if not ok:
        rows.append(dict(common, name=name, mode=mode, skipped=True))
        continue
      row = timed_row(name, compiled[mode], f, a, budget_s=budget_s)
      rows.append(dict(common, **row, mode=mode))
  return rows


# ---------------------------------------------------------------------------------------------
# Correlation variants.


def correlation_parity(max_shift: int, *, seed: int = 0) -> dict[str, dict[str, Any]]:
  """Every `correlation.IMPLS` form under jit against the twins, at the model's real shapes, with
  the model's `/ C` and a channels-first round trip (the jax 0.10.2 roll miscompile case):
  local 2 x 128 x 128 x 8 (the full grid) and halo 2 x (32 + 2r) x (64 + 2r) x 80 (the crop)."""
  rng = np.random.default_rng(seed)
  r = max_shift
  cases = {"local_2x128x128x8": ("local_correlation", ref_corr.local_correlation, (2, 128, 128, 8)),
           f"halo_2x{32 + 2 * r}x{64 + 2 * r}x80": ("halo_correlation", ref_corr.halo_correlation,
                                                  (2, 32 + 2 * r, 64 + 2 * r, 80))}
  results = {impl: {"ok": True, "max_abs_err": 0.0} for impl in correlation_lib.IMPLS}
  for fn_name, twin, shape in cases.values():
    f1 = rng.standard_normal(shape).astype(np.float32)
    f2 = rng.standard_normal(shape).astype(np.float32)
    want = twin(f1, f2, r) / shape[-1]
    for impl in correlation_lib.IMPLS:

      def composed(a, b, impl=impl, fn_name=fn_name):
        corr = getattr(correlation_lib, fn_name)(a, b, r, impl=impl) / a.shape[-1]
        return jnp.moveaxis(jnp.moveaxis(corr, -1, 1), 1, -1)

      got = np.asarray(jax.jit(composed)(f1, f2), np.float64)
      err = float(np.max(np.abs(got - want)))
      results[impl]["max_abs_err"] = max(results[impl]["max_abs_err"], err)
      results[impl]["ok"] &= bool(np.allclose(got, want, rtol=1e-5, atol=1e-5))
  return results


def bench_correlation(*, pairs: int, channels: int, max_shift: int, crop_shape, grid_shape,
                      budget_s: float, parity: dict[str, dict] | None = None,
                      crop_where: str = "crop+halo") -> list[dict]:
  """Forward and forward + backward of every correlation form on the full grid (zero padding,
  `local_correlation`; skipped when `grid_shape` is None) and on the crop with its r-cell halo
  (`halo_correlation`; rows with `where=crop_where`)."""
  r = max_shift
  rng = np.random.default_rng(11)
  cases = [] if grid_shape is None else [("full", "local_correlation",
                                           (pairs, *grid_shape, channels))]
  cases.append((crop_where, "halo_correlation",
                (pairs, crop_shape[0] + 2 * r, crop_shape[1] + 2 * r, channels)))
  rows = []
  for where, fn_name, shape in cases:
    f1 = jnp.asarray(rng.standard_normal(shape).astype(np.float32))
    f2 = jnp.asarray(rng.standard_normal(shape).astype(np.float32))
    trim = 0 if where == "full" else 2 * r  # the halo form returns the centre
    out_shape = (pairs, shape[1] - trim, shape[2] - trim, (2 * r + 1) ** 2)
    cotangent = jnp.asarray(rng.standard_normal(out_shape).astype(np.float32))
    for impl in correlation_lib.IMPLS:
      fn = functools.partial(getattr(correlation_lib, fn_name), max_shift=r, impl=impl)
      both = fwd_bwd(fn, (0, 1))
      ok = parity is None or parity.get(impl, {}).get("ok", False)
      common = {"kernel": "correlation", "variant": impl, "where": where, "parity_ok": ok,
                "parity_twin": None if parity is None else parity.get(impl),
                "shape": "x".join(map(str, shape)) + f" r={r}"}
      for mode, f, a in (("fwd", fn, (f1, f2)), ("fwd+bwd", both, (f1, f2, cotangent))):
        name = f"correlation[{impl}] {where} {mode}"
        if not ok:
          rows.append(dict(common, name=name, mode=mode, skipped=True))
          continue
        rows.append(dict(common, **benchmark_fn(name, f, a, budget_s=budget_s), mode=mode))
  return rows


def fastest_variant(rows: list[dict], kernel: str, mode: str = "fwd+bwd",
                    where: str | None = None) -> str | None:
  """The variant with the smallest median among the parity-passing timed rows."""
  timed = [r for r in rows if r.get("kernel") == kernel and r.get("mode") == mode
           and not r.get("skipped") and (where is None or r.get("where") == where)]
  return min(timed, key=lambda r: r["median_s"])["variant"] if timed else None


# ---------------------------------------------------------------------------------------------
# Model stages.


# Benchmark stage -> the `BEVOdom` stage method it runs (`BEVOdom.__call__` composes them).
MODEL_STAGES = {"encoder": "encode", "lift_splat": "to_bev", "correlation": "correlate",
                "decoder": "decode", "refine": "refine"}


def stage_variables(variables, stage: str) -> dict:
  """The part of the model's variables that benchmark stage `stage` reads (its arguments)."""
  return models.stage_variables(variables, MODEL_STAGES[stage])


def model_stages(model_cfg: config_lib.ModelConfig, image_hw: tuple[int, int], *,
                 corr_impl: str | None = None) -> dict[str, Callable]:
  """The inference stages of `BEVOdom`: its own stage methods (`model.apply(..., method=)`), so
  the chain is the model's wiring, for either encoder family.

  Returns {name: fn(v, *inputs)}, `v` = `stage_variables(variables, name)` (that stage's part of
  the full model's variables; {} for the correlation):
    encoder(v, frames f32[2B, H, W, 3], K2, cam_to_ego2) -> (depth_probs f32[2B, h, w, D],
      context f32[2B, h, w, C]): the image network and the depth distribution
    lift_splat(v, depth_probs, context, K2, cam_to_ego2) -> (bev f32[2B, X', Y', C], occupied
      f32[2B, X', Y', 1]): lift-splat, the optional BEV conv + norm and feature normalisation
    correlation(v, bev) -> corr f32[B, X, Y, K] (after the optional / C), form `corr_impl`
    decoder(v, corr) -> pose
    refine(v, bev, occupied, pose) -> the refined pose (only with `model.decoder.refine`: frame
      t+1's maps resampled under `pose`, the second correlation and decoder)
  """
  model = models.build_model(model_cfg)
  image_hw = tuple(image_hw)

  def encoder(variables, frames, K2, cam_to_ego2):
    return model.apply(variables, frames, K2, cam_to_ego2, train=False, method="encode")

  def lift_splat(variables, depth_probs, context, K2, cam_to_ego2):
    return model.apply(variables, depth_probs, context, K2, cam_to_ego2, image_hw=image_hw,
                       train=False, method="to_bev")

  def correlation(variables, bev):
    corr, _ = model.apply(variables, bev, impl=corr_impl, method="correlate")
    return corr

  def decoder(variables, corr):
    return model.apply(variables, corr, train=False, method="decode")

  def refine(variables, bev, occupied, pose):
    return model.apply(variables, bev, occupied, pose, train=False, method="refine")

  stages = {"encoder": encoder, "lift_splat": lift_splat, "correlation": correlation,
            "decoder": decoder}
  if model_cfg.decoder.refine:
    stages["refine"] = refine
  return stages


def model_inputs(data_cfg: config_lib.DataConfig, pairs: int, *, seed: int = 0):
  """Random normalised images f32[B, 2, H, W, 3], K f32[B, 3, 3], cam_to_ego f32[B, 4, 4]."""
  height, width = data_cfg.image_hw
  rng = np.random.default_rng(seed)
  images = rng.standard_normal((pairs, 2, height, width, 3)).astype(np.float32)
  K, cam_to_ego = cameras(pairs, (height, width), seed=seed + 1)
  return images, K, cam_to_ego


def columns_fast_path(model_cfg: config_lib.ModelConfig, image_hw, K, cam_to_ego) -> bool:
  """Whether the model's lift-splat is "columns" and takes its fast branch for these cameras."""
  lss_cfg = model_cfg.lss
  if lss_cfg.splat != "columns":
    return False
  halo = model_cfg.correlation.max_shift if model_cfg.correlation.halo else 0
  ids = lss.bev_cell_ids(K, cam_to_ego, image_hw=image_hw, stride=model_cfg.encoder.lift_stride,
                         lss_cfg=lss_cfg, halo=halo)
  _, _, win_x, win_y = lss.bev_window(lss_cfg, halo)
  return bool(lss.row_invariant_cells(ids, win_x * win_y)[0])


def run_stages(stages, variables, images, K, cam_to_ego):
  """Runs the stage chain (each stage jitted on its own, on its own part of `variables`);
  returns {stage: (inputs, output)}, inputs[0] being that part."""
  batch = images.shape[0]
  frames = images.reshape(batch * 2, *images.shape[2:])  # [2B, H, W, 3], row 2b + t
  K2, cam_to_ego2 = jnp.repeat(K, 2, axis=0), jnp.repeat(cam_to_ego, 2, axis=0)
  chain = {}

  def run(name, *args):
    inputs = (stage_variables(variables, name),) + args
    chain[name] = (inputs, jax.jit(stages[name])(*inputs))
    return chain[name][1]

  probs, context = run("encoder", frames, K2, cam_to_ego2)
  bev, occupied = run("lift_splat", probs, context, K2, cam_to_ego2)
  corr = run("correlation", bev)
  pose = run("decoder", corr)
  if "refine" in stages:
    run("refine", bev, occupied, pose)
  return chain


def check_stage_composition(model, model_cfg, variables, images, K, cam_to_ego, *,
                            atol=1e-4, rtol=1e-4) -> dict[str, Any]:
  """Full model (`train=False`) against the stage chain, once per correlation form.

  Checks BEV, correlation and pose. Returns {impl: {"ok", "max_abs_err"}} and the chain of the
  default form under "chain".
  """
  pose, aux = jax.jit(lambda v, i, k, t: model.apply(v, i, k, t, train=False))(
      variables, images, K, cam_to_ego)
  want = {"bev": np.asarray(aux["bev"], np.float64).reshape(-1, *aux["bev"].shape[2:]),
          "corr": np.asarray(aux["corr"], np.float64),
          "xy": np.asarray(pose["xy"], np.float64),
          "cossin": np.asarray(pose["cossin"], np.float64)}
  report: dict[str, Any] = {}
  for impl in (None,) + tuple(correlation_lib.IMPLS):
    chain = run_stages(model_stages(model_cfg, tuple(images.shape[2:4]), corr_impl=impl),
                       variables, images, K, cam_to_ego)
    pose = chain["refine" if "refine" in chain else "decoder"][1]
    got = {"bev": chain["lift_splat"][1][0], "corr": chain["correlation"][1],
           "xy": pose["xy"], "cossin": pose["cossin"]}
    errs = {k: float(np.max(np.abs(np.asarray(got[k], np.float64) - want[k]))) for k in want}
    scale = {k: max(1.0, float(np.max(np.abs(want[k])))) for k in want}
    ok = all(errs[k] <= atol + rtol * scale[k] for k in want)
    report["default" if impl is None else impl] = {"ok": ok, "max_abs_err": errs}
    if impl is None:
      report["chain"] = chain
  return report


def bench_stages(chain: dict, stages: dict, *, budget_s: float,
                 taken_branch: bool = False) -> list[dict]:
  """Times each stage on the inputs the chain fed it (`taken_branch`: see `compile_aot`; only the
  lift_splat stage holds the splat). A stage's variables are its arguments (their bytes count)."""
  rows = []
  for name in [n for n in MODEL_STAGES if n in stages]:
    inputs, _ = chain[name]
    rows.append(dict(benchmark_fn(f"stage {name}", stages[name], inputs, budget_s=budget_s,
                                  taken_branch=taken_branch and name == "lift_splat"),
                     kernel="stage", variant=name))
  return rows


def bench_inference(model, variables, data_cfg, pairs: int, *, budget_s: float,
                    taken_branch: bool = False) -> dict:
  """`model.apply(train=False)` on `pairs` pairs; frames/s = pairs/s (online VO: each new frame
  makes one new pair with its predecessor; both BEVs are recomputed, nothing is cached)."""
  images, K, cam_to_ego = (jnp.asarray(x) for x in model_inputs(data_cfg, pairs))
  forward = lambda v, i, k, t: model.apply(v, i, k, t, train=False)[0]
  row = benchmark_fn(f"inference B={pairs}", forward, (variables, images, K, cam_to_ego),
                     budget_s=budget_s, taken_branch=taken_branch)
  row.update(kernel="inference", pairs=pairs, frames_per_s=pairs / row["median_s"])
  return row


# ---------------------------------------------------------------------------------------------
# Train step.


def train_batch(cfg: config_lib.Config, global_batch: int, mesh, *, seed: int = 0) -> dict:
  """A random training batch (the train keys), sharded on `mesh`'s data axis; with
  `data.pair_chain_length` L > 1 laid out as the pipeline's chains (pair k's frame t+1 is pair
  k+1's frame t, one camera per chain)."""
  images, K, cam_to_ego = model_inputs(cfg.data, global_batch, seed=seed)
  length = cfg.data.pair_chain_length
  if length > 1:
    for k in range(global_batch):
      if k % length:
        images[k, 0], K[k], cam_to_ego[k] = images[k - 1, 1], K[k - 1], cam_to_ego[k - 1]
  rng = np.random.default_rng(seed + 2)
  rel = np.stack([rng.uniform(0.0, 2.0, global_batch), rng.uniform(-0.3, 0.3, global_batch),
                  rng.uniform(-0.2, 0.2, global_batch)], -1).astype(np.float32)
  host = {"images": images, "K": K, "cam_to_ego": cam_to_ego, "rel_3dof": rel}
  return sharding_lib.host_to_global(host, mesh, global_batch)


def _train_step_args(cfg: config_lib.Config, mesh, global_batch: int):
  """(state, batch, rng) of the train step: the preset's initial state, a synthetic batch."""
  sharding_lib.check_global_batch(global_batch, mesh)
  init_rng, dropout_rng = train_lib.init_rngs(cfg.train.seed)
  state = train_lib.create_train_state(cfg, mesh, init_rng)
  batch = train_batch(cfg, global_batch, mesh)
  return state, batch, jax.device_put(dropout_rng, sharding_lib.replicated(mesh))


def _prepare_train_step(cfg: config_lib.Config, mesh, global_batch: int, *,
                        form: str | None = None, taken_branch: bool = False):
  """(call, row): `call()` runs one optimiser update (state donated and fed back) and returns
  (state, metrics); `row` has everything but the timing."""
  state, batch, rng = _train_step_args(cfg, mesh, global_batch)
  step = train_lib.make_train_step(cfg, mesh, form)
  compiled = compile_aot(step, state, batch, rng, jitted=True, taken_branch=taken_branch)
  holder = {"state": state}

  def call():
    holder["state"], metrics = compiled(holder["state"], batch, rng)
    return holder["state"], metrics

  row = {"name": f"train_step B={global_batch} devices={mesh.size} [{_step_label(cfg)}]",
         "kernel": "train_step", "lowering": lowering_lib.resolve(cfg.model.lowering),
         "pair_chain_length": cfg.data.pair_chain_length,
         "batch": global_batch, "devices": mesh.size, "form": form or cfg.train.step_form,
         "lower_s": compiled.lower_s, "compile_s": compiled.compile_s, "flops": compiled.flops,
         "bytes_accessed": compiled.bytes_accessed,
         "must_bytes": 2 * nbytes(state) + nbytes(batch),
         "peak_bytes": compiled.memory.get("peak_bytes"), "memory": compiled.memory}
  if compiled.flops_all_cond_branches is not None:
    row["flops_all_cond_branches"] = compiled.flops_all_cond_branches
  return call, row


def _finish_train_row(call, row: dict, times: Sequence[float]) -> dict:
  _, metrics = call()
  times_arr = np.asarray(times)
  row = dict(row, finite=bool(jax.device_get(metrics["finite"])),
             median_s=float(np.median(times_arr)), p90_s=float(np.percentile(times_arr, 90)),
             min_s=float(times_arr.min()), iterations=len(times),
             times_s=[round(t, 6) for t in times])
  row["pairs_per_s"] = row["batch"] / row["median_s"]
  return row


def bench_train_step(cfg: config_lib.Config, mesh, global_batch: int, *, budget_s: float,
                     form: str | None = None, taken_branch: bool = False) -> dict:
  """One optimiser update per call (state donated and fed back); pairs/s = batch / median."""
  call, row = _prepare_train_step(cfg, mesh, global_batch, form=form, taken_branch=taken_branch)
  with jax.transfer_guard("disallow"):
    timing = time_calls(call, budget_s=budget_s)
  return _finish_train_row(call, row, timing["times_s"])


def bench_train_steps_alternating(cfgs: Sequence[config_lib.Config], mesh, global_batch: int, *,
                                  budget_s: float, rounds: int = 3,
                                  taken_branch: bool = False) -> list[dict]:
  """`bench_train_step` of each config, timed in `rounds` alternating turns of budget_s / rounds
  each (A B C A B C ...), so that a change of the machine's load hits every row alike: the
  ratios between the rows are what these are for."""
  prepared = [_prepare_train_step(c, mesh, global_batch, taken_branch=taken_branch)
              for c in cfgs]
  times: list[list[float]] = [[] for _ in cfgs]
  with jax.transfer_guard("disallow"):
    for turn in range(rounds):
      for (call, _), out in zip(prepared, times):
        out += time_calls(call, budget_s=budget_s / rounds, min_iters=2,
                          warmup=1 if turn == 0 else 0)["times_s"]
  return [_finish_train_row(call, row, t) for (call, row), t in zip(prepared, times)]


def train_step_memory(cfg: config_lib.Config, global_batch: int) -> dict:
  """Shape-only AOT compile of the train step on a 1-device mesh; `memory_analysis()` sizes.

  No arrays are allocated (abstract state and batch), so the paper model at batch 16 can be
  compiled on a CPU host. XLA CPU and GPU schedule buffers differently: this is an estimate.
  """
  mesh = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  state = train_lib.abstract_train_state(cfg, mesh)
  dat, rep = sharding_lib.data_sharded(mesh), sharding_lib.replicated(mesh)
  height, width = cfg.data.image_hw
  shape = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32, sharding=dat)
  batch = {"images": shape(global_batch, 2, height, width, 3), "K": shape(global_batch, 3, 3),
           "cam_to_ego": shape(global_batch, 4, 4), "rel_3dof": shape(global_batch, 3)}
  rng = jax.ShapeDtypeStruct((), jax.random.key(0).dtype, sharding=rep)
  compiled = compile_aot(train_lib.make_train_step(cfg, mesh), state, batch, rng, jitted=True)
  return {"config": cfg.name, "batch": global_batch, "lower_s": compiled.lower_s,
          "compile_s": compiled.compile_s, "flops": compiled.flops,
          "state_bytes": nbytes(state), "backend": jax.default_backend(), **compiled.memory}


_CONV_PRIMITIVES = ("conv_general_dilated", "dot_general")
_CONTROL_FLOW = ("cond", "while", "scan")


def live_ops(closed_jaxpr, primitives: tuple[str, ...]
             ) -> tuple[list[tuple[Any, int]], set[str]]:
  """The equations of `primitives` a program runs: ([(eqn, count)], control flow).

  Dead equations are dropped first (`dce_jaxpr`: e.g. the primal conv that `jax.vjp` traces
  inside a custom backward, which XLA removes too); nested jaxprs (pjit, custom_vjp calls) are
  walked with their multiplicity. Equations of the same primitive, operand shapes and dtypes
  and params are one entry with their count. The second item names the control-flow
  primitives met (a cond would count both branches).
  """
  from jax._src.interpreters import partial_eval as pe  # noqa: PLC0415  (no public DCE)
  from jax.extend import core as jex_core  # noqa: PLC0415
  found: dict = {}  # key -> [eqn, count]
  control: set[str] = set()

  def walk(jp):
    jp, _ = pe.dce_jaxpr(jp, [True] * len(jp.outvars))
    for e in jp.eqns:
      if e.primitive.name in primitives:
        key = (e.primitive.name, tuple((tuple(v.aval.shape), str(v.aval.dtype)) for v in e.invars),
               str(sorted((k, str(v)) for k, v in e.params.items())))
        found.setdefault(key, [e, 0])[1] += 1
      if e.primitive.name in _CONTROL_FLOW:
        control.add(e.primitive.name)
      for value in e.params.values():
        for sub in (value if isinstance(value, (list, tuple)) else [value]):
          if isinstance(sub, jex_core.ClosedJaxpr):
            walk(sub.jaxpr)
          elif isinstance(sub, jex_core.Jaxpr):
            walk(sub)

  walk(closed_jaxpr.jaxpr)
  return [(e, count) for e, count in found.values()], control


def live_convs_and_dots(closed_jaxpr) -> tuple[list[tuple[Any, int]], set[str]]:
  """`live_ops` of the convolutions and matmuls."""
  return live_ops(closed_jaxpr, _CONV_PRIMITIVES)


def train_step_jaxpr(cfg: config_lib.Config, mesh, global_batch: int, *,
                     taken_branch: bool = False):
  """The preset's train step at `global_batch`, traced (not run); `taken_branch`: the
  "columns" splat as its fast branch alone."""
  state, batch, rng = _train_step_args(cfg, mesh, global_batch)
  with lss.columns_fast_branch_only() if taken_branch else contextlib.nullcontext():
    return jax.make_jaxpr(train_lib.make_train_step(cfg, mesh))(state, batch, rng)


def train_step_convs_and_dots(cfg: config_lib.Config, mesh, global_batch: int, *,
                              taken_branch: bool = False):
  """`live_convs_and_dots` of the preset's train step at `global_batch` (traced, not run)."""
  return live_convs_and_dots(train_step_jaxpr(cfg, mesh, global_batch, taken_branch=taken_branch))


def train_step_convs(cfg: config_lib.Config, mesh, global_batch: int, *, budget_s: float = 0.05,
                     taken_branch: bool = False) -> dict:
  """Every convolution and matmul of the train step, each compiled and timed alone at its shape
  (random operands; median of `time_calls`), summed with its multiplicity: the time the step
  would take if nothing but XLA's own conv and GEMM kernels cost anything.

  `taken_branch`: trace the "columns" splat as its fast branch alone (`compile_aot`). With any
  other control flow around them the sum is no floor: {"skipped": why}.
  """
  ops, control = train_step_convs_and_dots(cfg, mesh, global_batch, taken_branch=taken_branch)
  if control:
    return {"skipped": f"the step has control flow ({', '.join(sorted(control))}): a sum over "
                       "its convolutions would count branches that do not run"}
  rows, key_rng = [], np.random.default_rng(0)
  for e, count in ops:
    args = [jnp.asarray(key_rng.standard_normal(v.aval.shape).astype(v.aval.dtype))
            for v in e.invars]
    compiled = compile_aot(functools.partial(e.primitive.bind, **e.params), *args)
    timing = time_calls(lambda c=compiled, a=args: c(*a), budget_s=budget_s, min_iters=5)
    rows.append({"primitive": e.primitive.name, "shapes": [list(v.aval.shape) for v in e.invars],
                 "count": count, "median_s": timing["median_s"], "flops": compiled.flops or 0.0})
  rows.sort(key=lambda r: -r["count"] * r["median_s"])
  seconds = sum(r["count"] * r["median_s"] for r in rows)
  flops = sum(r["count"] * r["flops"] for r in rows)
  return {"config": cfg.name, "batch": global_batch, "distinct": len(rows),
          "count": sum(r["count"] for r in rows), "seconds": seconds, "flops": flops,
          "flop_per_s": flops / seconds if seconds else None, "largest": rows[:8]}


# ---------------------------------------------------------------------------------------------
# Machine description and report.


def machine_info() -> dict[str, Any]:
  """CPU model, cores, memory, device kind, allocator (`allocator.describe`), versions,
  XLA_FLAGS, GLIBC_TUNABLES."""
  cpu = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as f:
      names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    cpu = names[0] if names else cpu
  except OSError:
    pass
  memory_gib = None
  try:
    memory_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / GIB
  except (ValueError, OSError, AttributeError):
    pass
  preload = os.environ.get("LD_PRELOAD", "")
  allocator = allocator_lib.describe()
  device = jax.devices()[0]
  return {"cpu": cpu, "cpu_count": os.cpu_count(), "memory_gib": memory_gib,
          "backend": jax.default_backend(), "device_kind": device.device_kind,
          "device_count": jax.device_count(), "allocator": allocator, "ld_preload": preload,
          "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
          "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
          "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M %Z")}


def _fmt_s(seconds):
  if seconds is None:
    return "-"
  return f"{seconds * 1e3:.1f} ms" if seconds < 10 else f"{seconds:.1f} s"


def _fmt_num(value, unit=""):
  if value is None:
    return "-"
  for scale, prefix in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
    if abs(value) >= scale:
      return f"{value / scale:.2f} {prefix}{unit}"
  return f"{value:.2f} {unit}".strip()


def format_table(rows: list[dict]) -> str:
  """A fixed-width terminal table of timed rows."""
  header = ("name", "compile", "median", "p90", "iters", "FLOP/s", "bound", "of bound", "peak mem")
  lines = [header]
  for r in rows:
    if r.get("skipped"):
      lines.append((r["name"], "-", "PARITY FAILED: not timed", "", "", "", "", "", ""))
      continue
    fraction = r.get("fraction_of_bound")
    lines.append((r["name"], _fmt_s(r.get("compile_s")), _fmt_s(r.get("median_s")),
                  _fmt_s(r.get("p90_s")), str(r.get("iterations", "")),
                  _fmt_num(r.get("flop_per_s"), "FLOP/s"), r.get("bound", ""),
                  "-" if fraction is None else f"{100 * fraction:.1f} %",
                  _fmt_num(r.get("peak_bytes"), "B")))
  widths = [max(len(str(line[i])) for line in lines) for i in range(len(header))]
  out = []
  for index, line in enumerate(lines):
    out.append("  ".join(str(v).ljust(w) for v, w in zip(line, widths)).rstrip())
    if index == 0:
      out.append("  ".join("-" * w for w in widths))
  return "\n".join(out)


def markdown_table(header: Sequence[str], lines: Sequence[Sequence[Any]]) -> str:
  out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
  out += ["| " + " | ".join(str(v) for v in line) + " |" for line in lines]
  return "\n".join(out)


# ---------------------------------------------------------------------------------------------
# The whole run.

SECTIONS = ("limits", "kernels", "stages", "inference", "predict", "train", "scaling", "convs",
            "memory", "allocators")


@dataclasses.dataclass(frozen=True)
class Options:
  """What `run_benchmark` measures (the CLI's flags)."""

  config: str = "cpu"  # preset of the model stages, inference and train step
  # Global train batches (pairs), each on 1 device; () -> (batch_size / 2, batch_size) of the
  # preset with "scaling", (batch_size,) without.
  batches: tuple[int, ...] = ()
  devices: int = 1  # device scaling: the largest batch on 1, 2, 4, .. devices
  sections: tuple[str, ...] = SECTIONS
  budget_s: float = 1.5  # timed seconds per row (at least 3 calls, 2 when one call is slower)
  kernel_config: str = "paper"  # preset whose shapes the kernel variants run at
  kernel_images: int = 8  # lift-splat images (correlation: half as many pairs)
  gemm_sizes: tuple[int, ...] = ()  # () -> (1024, 2048) on CPU, (4096, 8192) elsewhere
  bandwidth_bytes: int = 0  # 0 -> 256 MiB on CPU, 1 GiB elsewhere
  memory_config: str = "paper"
  memory_batch: int = 16
  inference_batches: tuple[int, ...] = ()  # () -> (1, largest train batch)
  allocator_batch: int = 0  # 0 -> the largest train batch


@dataclasses.dataclass
class _Run:
  """What the sections share: the options, the preset, the batches and the results so far."""

  opts: Options
  get_config: Callable[[str], config_lib.Config]
  log: Callable[[str], None]
  allocator_runner: Callable[..., dict] | None
  cfg: config_lib.Config  # the preset `opts.config`
  batches: tuple[int, ...]  # the train batches (pairs)
  cpu: bool
  results: dict[str, Any]
  limits: dict[str, Any] | None = None  # set by `_limits`
  fast: bool = False  # set by `_columns_fast_path`
  # The model, its variables and (images, K, cam_to_ego) at the largest batch (`_model`).
  model: Any = None
  variables: Any = None
  inputs: tuple[jax.Array, ...] = ()

  def place(self, row: dict[str, Any]) -> dict[str, Any]:
    """`roofline(row, limits)` once the limits are measured, else the row as it is."""
    return roofline(row, self.limits) if self.limits else row


def _model(run: _Run) -> None:
  """Builds and initialises the model once, at the largest batch (stages and inference)."""
  if run.model is not None:
    return
  run.model = models.build_model(run.cfg.model)
  run.inputs = tuple(jnp.asarray(x) for x in model_inputs(run.cfg.data, max(run.batches)))
  run.variables = jax.jit(lambda key: run.model.init({"params": key, "dropout": key}, *run.inputs,
                                                     train=False))(jax.random.key(0))


def _limits(run: _Run) -> None:
  """fp32 GEMM FLOP/s and copy bandwidth: the bounds every later row is placed against."""
  opts = run.opts
  sizes = tuple(opts.gemm_sizes) or ((1024, 2048) if run.cpu else (4096, 8192))
  limits = {"gemm": measure_gemm(sizes, budget_s=opts.budget_s),
            "bandwidth": measure_bandwidth(
                opts.bandwidth_bytes or (256 * 2**20 if run.cpu else GIB), budget_s=opts.budget_s)}
  run.limits = run.results["limits"] = limits
  run.log(f"limits: fp32 GEMM {_fmt_num(limits['gemm']['flop_per_s'], 'FLOP/s')} (n = "
          f"{limits['gemm']['n']}), bandwidth {_fmt_num(limits['bandwidth']['bytes_per_s'], 'B/s')}"
          f" (copy into a donated buffer, in place: {limits['bandwidth']['in_place']})")


def _kernels(run: _Run) -> None:
  """Lift-splat and correlation variants at the `kernel_config` shapes, parity-checked first."""
  opts, results, log = run.opts, run.results, run.log
  kcfg = run.get_config(opts.kernel_config)
  lss_cfg, image_hw = kcfg.model.lss, kcfg.data.image_hw
  stride, r = kcfg.model.encoder.output_stride, kcfg.model.correlation.max_shift
  halo = r if kcfg.model.correlation.halo else 0
  log("parity: lift-splat variants vs the NumPy twin ...")
  ls_parity = lift_splat_parity(lss_cfg, image_hw, stride, halo)
  log("parity: correlation forms vs the NumPy twins (real shapes, / C, moveaxis) ...")
  corr_parity = correlation_parity(r)
  results["parity"] = {"lift_splat": ls_parity, "correlation": corr_parity}
  for kind, table in results["parity"].items():
    for variant, res in table.items():
      log(f"  {kind}[{variant}]: {'ok' if res['ok'] else 'FAILED'} (max abs err "
          f"{res['max_abs_err']:.2e})")
  rows = bench_lift_splat(lss_cfg, image_hw, stride, num_images=opts.kernel_images,
                          channels=lss_cfg.context_channels, halo=halo, budget_s=opts.budget_s,
                          parity=ls_parity)
  rows += bench_correlation(pairs=max(1, opts.kernel_images // 2),
                            channels=lss_cfg.context_channels, max_shift=r,
                            crop_shape=lss_cfg.crop_shape, grid_shape=lss_cfg.grid_shape,
                            budget_s=opts.budget_s, parity=corr_parity)
  # The correlation again at the preset's own shapes (its batch of pairs, channels and crop),
  # where `model.correlation.impl` is chosen: which form is fastest depends on the shape.
  pcfg = run.cfg
  preset_where = f"crop+halo {opts.config}"
  measure_preset = (pcfg.model.correlation.halo and opts.config != opts.kernel_config
                    and pcfg.model.correlation.max_shift == r)
  if measure_preset:
    rows += bench_correlation(pairs=pcfg.train.batch_size,
                              channels=pcfg.model.lss.context_channels, max_shift=r,
                              crop_shape=pcfg.model.lss.crop_shape, grid_shape=None,
                              budget_s=opts.budget_s, parity=corr_parity,
                              crop_where=preset_where)
  rows = [row if row.get("skipped") else run.place(row) for row in rows]
  results["kernels"] = rows
  where = "crop+halo" if halo else "full"
  results["defaults"] = {
      "lift_splat": {"configured": lss_cfg.splat,
                     "fastest": fastest_variant(rows, "lift_splat")},
      "correlation": {"configured": correlation_lib.default_impl(), "backend":
                      jax.default_backend(), "fastest_crop": fastest_variant(
                          rows, "correlation", where="crop+halo"),
                      "fastest_full": fastest_variant(rows, "correlation", where="full"),
                      "model_uses": where}}
  if measure_preset:
    results["defaults"]["correlation_preset"] = {
        "config": opts.config, "where": preset_where,
        "configured": correlation_lib.resolve_impl(pcfg.model.correlation.impl),
        "fastest": fastest_variant(rows, "correlation", where=preset_where)}
  log(format_table(rows))


def _columns_fast_path(run: _Run) -> None:
  """Model inputs use the KITTI rig: the "columns" splat takes its fast branch (FLOPs counted
  so)."""
  image_hw = run.cfg.data.image_hw
  run.fast = columns_fast_path(run.cfg.model, image_hw, *cameras(2, image_hw, seed=1))
  run.results["columns_fast_path"] = run.fast


def _stages(run: _Run) -> None:
  """The model's stage methods, each timed on its own, after checking that they compose."""
  _model(run)
  cfg = run.cfg
  run.log(f"stages ({run.opts.config}, B = {max(run.batches)} pairs): composition check ...")
  composition = check_stage_composition(run.model, cfg.model, run.variables, *run.inputs)
  chain = composition.pop("chain")
  run.results["composition"] = composition
  for impl, res in composition.items():
    run.log(f"  stages with correlation[{impl}] == full model: {res['ok']}")
  stage_rows = []
  for model_cfg in _with_baseline_model(cfg.model):
    lowering = lowering_lib.resolve(model_cfg.lowering)
    for row in bench_stages(chain, model_stages(model_cfg, cfg.data.image_hw),
                            budget_s=run.opts.budget_s, taken_branch=run.fast):
      stage_rows.append(run.place(dict(row, name=f"{row['name']} [{_model_label(model_cfg)}]",
                                       lowering=lowering)))
  run.results["stages"] = stage_rows
  run.log(format_table(stage_rows))


def _with_baseline_model(model_cfg: config_lib.ModelConfig) -> list[config_lib.ModelConfig]:
  """`[model_cfg]`, and `baseline_model_config(model_cfg)` when that differs; the variables are
  the same for both."""
  base = baseline_model_config(model_cfg)
  return [model_cfg] if _model_label(base) == _model_label(model_cfg) else [model_cfg, base]


# The chain length of the frame-sharing row the train section adds to a preset without it.
SHARING_ROW_CHAIN = 4


def baseline_model_config(model_cfg: config_lib.ModelConfig) -> config_lib.ModelConfig:
  """The model of the baseline (issue 13): the plain XLA ops and the backend's correlation form
  (`model.lowering="xla"`, `model.correlation.impl="auto"`); the variables are the same."""
  return dataclasses.replace(model_cfg, lowering="xla", correlation=dataclasses.replace(
      model_cfg.correlation, impl="auto"))


def baseline_step_config(cfg: config_lib.Config) -> config_lib.Config | None:
  """The train step the speed-up is measured against (issue 13): `baseline_model_config` and no
  frame sharing (`data.pair_chain_length=1`); None when `cfg` is that."""
  base = dataclasses.replace(cfg, model=baseline_model_config(cfg.model),
                             data=dataclasses.replace(cfg.data, pair_chain_length=1))
  return None if _step_label(base) == _step_label(cfg) else base


def _model_label(model_cfg: config_lib.ModelConfig) -> str:
  """"<lowering>", then ", <form> correlation" when `model.correlation.impl` is set."""
  label = lowering_lib.resolve(model_cfg.lowering)
  impl = model_cfg.correlation.impl
  return label if impl == "auto" else f"{label}, {impl} correlation"


def _step_label(cfg: config_lib.Config) -> str:
  """`_model_label`, then ", chains of L" with frame sharing, for the row names."""
  label = _model_label(cfg.model)
  chain = cfg.data.pair_chain_length
  return label if chain == 1 else f"{label}, chains of {chain}"


def _inference(run: _Run) -> None:
  """The full model's forward pass: frames/s at batch 1 and at the largest batch."""
  _model(run)
  infer_batches = tuple(run.opts.inference_batches) or tuple(sorted({1, max(run.batches)}))
  rows = [run.place(bench_inference(run.model, run.variables, run.cfg.data, b,
                                    budget_s=run.opts.budget_s, taken_branch=run.fast))
          for b in infer_batches]
  run.results["inference"] = rows
  run.log(format_table(rows))
  for row in rows:
    run.log(f"  inference B={row['pairs']}: {row['frames_per_s']:.2f} frames/s (pairs/s)")


def bench_predict(cfg: config_lib.Config, variables: Any, *, frames: int = 16, seed: int = 0
                  ) -> dict[str, Any]:
  """`experiments.predict`'s per-frame path on `frames` synthetic KITTI-size PNG frames: frames/s
  end to end (PNG decode, resize + K, normalise, encode once, decode the pair) and model only
  (the `StreamPredictor.push` part of the same frames); two warm-up pushes (compilation) first."""
  rng = np.random.default_rng(seed)
  pngs = [cv2.imencode(".png", rng.integers(0, 256, (*KITTI_HW, 3), dtype=np.uint8))[1]
          for _ in range(frames + 1)]
  c2e, _ = predict_lib.rig_cam_to_ego(cfg, None)

  def prepare(png):
    rgb = cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    image, K = predict_lib.network_input(rgb, K_KITTI, tuple(cfg.data.image_hw),
                                         tuple(getattr(cfg.data, "image_rows", (0.0, 1.0))))
    return predict_lib.normalize_image(image), K

  first, K = prepare(pngs[0])
  predictor = predict_lib.StreamPredictor(cfg, variables, K, c2e)
  predictor.push(first)
  predictor.push(first)  # compiles encode and the pair decode
  prep_s = push_s = 0.0  # per frame, interleaved: both see the same machine load
  for png in pngs[1:]:
    t0 = time.perf_counter()
    frame = prepare(png)[0]
    t1 = time.perf_counter()
    predictor.push(frame)
    t2 = time.perf_counter()
    prep_s, push_s = prep_s + t1 - t0, push_s + t2 - t1
  end_to_end, model_only = prep_s + push_s, push_s
  return {"name": "predict (per frame, batch 1)", "frames": frames,
          "image_hw": list(cfg.data.image_hw), "input_hw": list(KITTI_HW),
          "frames_per_s": frames / end_to_end, "model_frames_per_s": frames / model_only,
          "encodes": predictor.encode_calls}


def _predict(run: _Run) -> None:
  """`experiments.predict` end to end (incl. PNG decode) and model only, frames/s."""
  _model(run)
  row = bench_predict(run.cfg, run.variables)
  run.results["predict"] = row
  run.log(f"predict ({run.opts.config}, {row['input_hw'][0]}x{row['input_hw'][1]} PNG -> "
          f"{row['image_hw'][0]}x{row['image_hw'][1]}, {row['frames']} frames): "
          f"{row['frames_per_s']:.2f} frames/s end to end, {row['model_frames_per_s']:.2f} "
          "frames/s model only")


def _train(run: _Run) -> None:
  """The train step on 1 device (every batch with "scaling"), then on 2, 4, .. devices."""
  opts, cfg, batches, log = run.opts, run.cfg, run.batches, run.log
  one_device = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  train_rows = []
  for b in (batches if "scaling" in opts.sections else batches[:1]):
    log(f"train step ({opts.config}, B = {b}, 1 device) ...")
    train_rows.append(run.place(bench_train_step(cfg, one_device, b, budget_s=opts.budget_s,
                                                 taken_branch=run.fast)))
    log(f"  {train_rows[-1]['pairs_per_s']:.2f} pairs/s, compile "
        f"{train_rows[-1]['compile_s']:.1f} s")
  # At the largest batch, timed in alternation with the preset's step there: the step with the
  # plain XLA ops and no frame sharing (the baseline of the speed-up) and, for a preset without
  # it, the step with frame sharing.
  batch = max(batches)
  compared = [cfg]
  baseline = baseline_step_config(cfg)
  if baseline is not None:
    compared.append(baseline)
  if cfg.data.pair_chain_length == 1 and batch % SHARING_ROW_CHAIN == 0:
    compared.append(dataclasses.replace(cfg, data=dataclasses.replace(
        cfg.data, pair_chain_length=SHARING_ROW_CHAIN)))
  if len(compared) > 1:
    log(f"train step ({opts.config}, B = {batch}) alternating with "
        f"{', '.join(f'[{_step_label(c)}]' for c in compared[1:])} ...")
    rows = bench_train_steps_alternating(compared, one_device, batch, budget_s=2 * opts.budget_s,
                                         taken_branch=run.fast)
    for c, row in zip(compared[1:], rows[1:]):
      row["baseline" if c is baseline else "option"] = True
    train_rows += [run.place(dict(row, name=row["name"] + " (alternating)", alternating=True))
                   for row in rows[:1]] + [run.place(row) for row in rows[1:]]
    log("  " + ", ".join(f"{r['name']}: {r['pairs_per_s']:.2f} pairs/s" for r in rows))
  run.results["train"] = train_rows
  if "scaling" in opts.sections and opts.devices > 1:
    batch = max(batches)
    device_rows = [r for r in train_rows if r["batch"] == batch and not r.get("baseline")
                   and not r.get("option") and not r.get("alternating")]
    n = 2
    while n <= opts.devices:
      if batch % n == 0:
        mesh = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=n))
        log(f"train step ({opts.config}, B = {batch}, {n} devices) ...")
        device_rows.append(bench_train_step(cfg, mesh, batch, budget_s=opts.budget_s,
                                            taken_branch=run.fast))
        log(f"  {device_rows[-1]['pairs_per_s']:.2f} pairs/s")
      n *= 2
    run.results["device_scaling"] = device_rows
  log(format_table(train_rows + run.results.get("device_scaling", [])[1:]))


def _convs(run: _Run) -> None:
  """The preset's train step at the largest batch as its convolutions and matmuls alone, each
  timed in isolation (`train_step_convs`)."""
  batch = max(run.batches)
  run.log(f"convolutions and matmuls of the train step ({run.opts.config}, B = {batch}), each "
          "timed alone ...")
  one_device = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  convs = train_step_convs(run.cfg, one_device, batch, taken_branch=run.fast)
  run.results["train_convs"] = convs
  if "seconds" in convs:
    run.log(f"  {convs['count']} in all ({convs['distinct']} shapes): {_fmt_s(convs['seconds'])}"
            f", {convs['flops'] / 1e9:.1f} GFLOP")
  else:
    run.log(f"  skipped: {convs['skipped']}")


def _memory(run: _Run) -> None:
  """Shape-only compile of the `memory_config` train step at `memory_batch`: its peak memory."""
  opts = run.opts
  run.log(f"memory: shape-only compile of the {opts.memory_config} train step at batch "
          f"{opts.memory_batch} ...")
  memory = train_step_memory(run.get_config(opts.memory_config), opts.memory_batch)
  run.results["memory"] = memory
  run.log(f"  peak {memory['peak_bytes'] / GIB:.2f} GiB (compile {memory['compile_s']:.1f} s)")


# The YNNPACK fusion kinds of the program before issue 13's work (none; bevodom_jax/__init__.py
# now keeps its single dots): the "default" child's, so the bar's baseline is that program.
BASELINE_YNN_FUSION_TYPES = ""


def with_ynn_fusion_types(xla_flags: str, types: str) -> str:
  """`xla_flags` with its YNNPACK fusion flag (if any) replaced by one that sets `types`."""
  kept = [f for f in xla_flags.split() if not f.startswith(bevodom_jax.YNN_FLAG)]
  return " ".join([*kept, bevodom_jax.YNN_FLAG + types])


def allocator_variants() -> tuple[tuple[str, dict[str, str | None]], ...]:
  """The allocators the "allocators" section compares, in turn, as environment changes of the
  child process (None: unset). "default" is glibc as a process finds it and no YNNPACK fusion
  (`BASELINE_YNN_FUSION_TYPES`): the program before issue 13's work, whose baseline step is the
  bar's; "glibc-tuned" what the `experiments` commands run with (`bevodom_jax.allocator`);
  "tcmalloc" preloaded (both with the commands' YNNPACK fusion kinds)."""
  return (("default", {allocator_lib.OPT_OUT_VAR: allocator_lib.OPT_OUT_VALUE,
                       "GLIBC_TUNABLES": None, "LD_PRELOAD": None,
                       "XLA_FLAGS": with_ynn_fusion_types(os.environ.get("XLA_FLAGS", ""),
                                                          BASELINE_YNN_FUSION_TYPES)}),
          ("glibc-tuned", {"GLIBC_TUNABLES": allocator_lib.GLIBC_TUNABLES, "LD_PRELOAD": None}),
          ("tcmalloc", {"LD_PRELOAD": TCMALLOC_PATH, "GLIBC_TUNABLES": None}))


def _allocators(run: _Run) -> None:
  """The train section in fresh processes, one per allocator of `allocator_variants()`, in
  alternating turns (Linux CPU): the preset's step and the baseline step under each."""
  opts = run.opts
  if run.allocator_runner is None or platform.system() != "Linux" or not run.cpu:
    run.results["allocators"] = {"skipped": "Linux CPU only, and needs the CLI's subprocess runner"}
    return
  batch = opts.allocator_batch or max(run.batches)
  # Interleaved (A B C A B C) so that load from other processes on a shared machine hits every
  # allocator alike; the first run fills a compilation cache the others reuse.
  runs: dict[str, Any] = {}
  for name, env in allocator_variants() * 2:
    preload = env.get("LD_PRELOAD")
    if preload and not os.path.exists(preload):
      runs[name] = {"skipped": f"{preload} missing: apt-get install -y libtcmalloc-minimal4"}
      continue
    run.log(f"allocator {name}: train step in a subprocess ...")
    rows = run.allocator_runner(opts.config, batch, opts.budget_s, env)
    entry = runs.setdefault(name, {"runs": []})
    if "error" in rows:
      entry["runs"].append(rows)
      continue
    own = [r for r in rows["train"] if r["batch"] == batch and not r.get("baseline")
           and not r.get("option")]
    base = [r for r in rows["train"] if r.get("baseline")]
    entry["allocator"] = rows["allocator"]
    entry["runs"].append({"median_s": own[-1]["median_s"], "min_s": own[-1]["min_s"],
                          "name": own[-1]["name"],
                          **({"baseline_median_s": base[0]["median_s"],
                              "baseline_min_s": base[0]["min_s"],
                              "baseline_name": base[0]["name"]} if base else {})})
    run.log(f"  {name}: {batch / own[-1]['median_s']:.2f} pairs/s"
            + (f" (baseline {batch / base[0]['median_s']:.2f})" if base else ""))
  for entry in runs.values():
    timed = [r for r in entry.get("runs", []) if "median_s" in r]
    if timed:
      entry["batch"] = batch
      entry["median_s"] = float(np.median([r["median_s"] for r in timed]))
      entry["min_s"] = min(r["min_s"] for r in timed)
      entry["pairs_per_s"] = batch / entry["median_s"]
      if all("baseline_median_s" in r for r in timed):
        entry["baseline_median_s"] = float(np.median([r["baseline_median_s"] for r in timed]))
        entry["baseline_min_s"] = min(r["baseline_min_s"] for r in timed)
        entry["baseline_pairs_per_s"] = batch / entry["baseline_median_s"]
  run.results["allocators"] = runs


# The run, in order: (step, the sections that need it; None: every run). The limits are measured
# whenever rows are placed against them; the fast-path flag is recorded on every run.
_STEPS: tuple[tuple[Callable[[_Run], None], tuple[str, ...] | None], ...] = (
    (_limits, ("limits", "kernels", "stages", "train")),
    (_kernels, ("kernels",)),
    (_columns_fast_path, None),
    (_stages, ("stages",)),
    (_inference, ("inference",)),
    (_predict, ("predict",)),
    (_train, ("train", "scaling")),
    (_convs, ("convs",)),
    (_memory, ("memory",)),
    (_allocators, ("allocators",)),
)


def run_benchmark(opts: Options, *, get_config: Callable[[str], config_lib.Config],
                  log: Callable[[str], None] = print,
                  allocator_runner: Callable[..., dict] | None = None) -> dict[str, Any]:
  """Runs the sections of `opts` and returns a JSON-ready dict (see README "Benchmarks").

  `get_config(name) -> Config`: the presets `opts` names (the CLI passes
  `experiments.configs.kitti.get_config`).
  `allocator_runner(config, batch, budget_s, env) -> {"train": rows, "allocator": str}` (or
  {"error": str}): runs the train section (`--only train`) in a fresh process with the
  environment changed by `env` (a value None unsets the variable); the CLI passes one, without
  it the "allocators" section is skipped.
  """
  unknown = set(opts.sections) - set(SECTIONS)
  if unknown:
    raise ValueError(f"benchmark sections: unknown {sorted(unknown)}; known: {SECTIONS}")
  cfg = get_config(opts.config)
  default_batch = cfg.train.batch_size
  batches = tuple(opts.batches) or (
      (default_batch // 2, default_batch) if "scaling" in opts.sections and default_batch > 1
      else (default_batch,))
  results: dict[str, Any] = {"machine": machine_info(), "options": dataclasses.asdict(opts),
                             "config": opts.config}
  log(f"machine: {results['machine']['cpu']} x{results['machine']['cpu_count']}, "
      f"{results['machine']['device_kind']} ({results['machine']['backend']}), allocator "
      f"{results['machine']['allocator']}")
  run = _Run(opts=opts, get_config=get_config, log=log, allocator_runner=allocator_runner,
             cfg=cfg, batches=batches, cpu=jax.default_backend() == "cpu", results=results)
  for step, sections in _STEPS:
    if sections is None or any(s in opts.sections for s in sections):
      step(run)
  results["targets"] = targets(results)
  return results


def targets(results: dict[str, Any]) -> list[dict[str, Any]]:
  """The issue's targets, each {name, value, goal, met} (met None: not measurable here)."""
  out = []
  limits = results.get("limits")
  rows = results.get("kernels", [])
  bandwidth = limits["bandwidth"]["bytes_per_s"] if limits else None
  peak = limits["gemm"]["flop_per_s"] if limits else None

  def row_of(kernel, variant, mode="fwd+bwd", where=None):
    for r in rows:
      if (r.get("kernel") == kernel and r.get("variant") == variant and r.get("mode") == mode
          and (where is None or r.get("where") == where) and not r.get("skipped")):
        return r
    return None

  defaults = results.get("defaults", {})
  if rows and defaults:
    splat = defaults["lift_splat"]["configured"]
    fused, cumsum = row_of("lift_splat", splat), row_of("lift_splat", "cumsum")
    if fused and cumsum:
      ratio = fused["median_s"] / cumsum["median_s"]
      out.append({"name": f"lift-splat fwd+bwd [{splat}] / [cumsum]", "value": ratio,
                  "value_of_minima": fused["min_s"] / cumsum["min_s"], "goal": "<= 0.1",
                  "met": ratio <= 0.1})
    if fused and bandwidth:
      lifted_s = fused["lifted_bytes"] / bandwidth
      ratio = fused["median_s"] / lifted_s
      out.append({"name": f"lift-splat fwd+bwd [{splat}] / (lifted tensor bytes / bandwidth)",
                  "value": ratio, "goal": "<= 4", "met": ratio <= 4.0})
      ratio = fused["median_s"] / (fused["must_bytes"] / bandwidth)
      out.append({"name": f"lift-splat fwd+bwd [{splat}] / (inputs + outputs bytes / bandwidth)"
                          " (never materialised)", "value": ratio, "goal": "report",
                  "met": None})
    impl = defaults["correlation"]["configured"]
    fastest = defaults["correlation"]["fastest_crop"]
    mine, best = row_of("correlation", impl, where="crop+halo"), row_of(
        "correlation", fastest, where="crop+halo")
    if mine and best:
      ratio = mine["median_s"] / best["median_s"]
      out.append({"name": f"correlation crop fwd+bwd [{impl}, default] / fastest [{fastest}]",
                  "value": ratio, "value_of_minima": mine["min_s"] / best["min_s"],
                  "goal": "<= 2", "met": ratio <= 2.0})
    preset = defaults.get("correlation_preset")
    if preset:
      mine, best = (row_of("correlation", preset[k], where=preset["where"])
                    for k in ("configured", "fastest"))
      if mine and best:
        ratio = mine["median_s"] / best["median_s"]
        out.append({"name": f"correlation crop fwd+bwd at the {preset['config']} preset's shape "
                            f"[{preset['configured']}, model.correlation.impl] / fastest "
                            f"[{preset['fastest']}]",
                    "value": ratio, "value_of_minima": mine["min_s"] / best["min_s"],
                    "goal": "<= 1.25", "met": ratio <= 1.25})
  cpu = results["machine"]["backend"] == "cpu"
  # Goals of issue 13 (README "Benchmarks"), on the preset's own rows: its encoder stage, its
  # step at its batch (the alternating one), the ratio to the baseline timed alongside it.
  for stage in [r for r in results.get("stages", []) if r["variant"] == "encoder"][:1]:
    if stage.get("fraction_of_gemm") is not None:
      out.append({"name": f"image encoder forward ({results['config']}, lowering "
                          f"{stage.get('lowering', 'xla')}) FLOP/s / GEMM FLOP/s",
                  "value": stage["fraction_of_gemm"], "goal": ">= 0.7 (CPU)",
                  "met": stage["fraction_of_gemm"] >= 0.7 if cpu else None})
  train_rows = results.get("train", [])
  convs = results.get("train_convs", {})
  own = [r for r in train_rows if not r.get("baseline") and not r.get("option")]
  for row in sorted(own, key=lambda r: r["batch"])[-1:]:  # the preset's step at its batch
    if row.get("fraction_of_gemm") is not None:
      out.append({"name": f"train step ({results['config']}, B = {row['batch']}, lowering "
                          f"{row.get('lowering', 'xla')}) FLOP/s / GEMM FLOP/s",
                  "value": row["fraction_of_gemm"], "goal": ">= 0.35 (CPU)",
                  "met": row["fraction_of_gemm"] >= 0.35 if cpu else None})
    if row.get("bytes_accessed") and row.get("median_s") and bandwidth:
      # The memory roofline beside the FLOP one: XLA's byte count over the copy bandwidth of
      # the same run. It counts every fusion's operands in full, re-reads served from cache
      # included, so it is no hard floor (values below 1 occur), only the other roof to read.
      roof_s = row["bytes_accessed"] / bandwidth
      out.append({"name": f"train step ({results['config']}, B = {row['batch']}) median / "
                          "(XLA's bytes accessed / bandwidth)",
                  "value": row["median_s"] / roof_s, "goal": "report", "met": None})
    if convs.get("seconds") and convs["batch"] == row["batch"] and row.get("median_s"):
      out.append({"name": f"train step's convolutions + matmuls alone ({convs['count']}, each "
                          f"timed in isolation, summed) / the step's median (B = {row['batch']})",
                  "value": convs["seconds"] / row["median_s"], "goal": "report", "met": None})
  for base in [r for r in train_rows if r.get("baseline")][:1]:
    # The preset's own step at the baseline's batch, timed in alternation with it (the last
    # such row before it).
    mine = [r for r in train_rows[:train_rows.index(base)] if r["batch"] == base["batch"]
            and r["devices"] == base["devices"]]
    if mine:
      row = mine[-1]
      ratio = row["pairs_per_s"] / base["pairs_per_s"]
      label = lambda r: r["name"][r["name"].index("["):r["name"].index("]") + 1]
      out.append({"name": f"train step pairs/s {label(row)} / {label(base)} (B = {row['batch']}, "
                          "alternating, same run)",
                  "value": ratio, "value_of_minima": base["min_s"] / row["min_s"],
                  "goal": ">= 3", "met": ratio >= 3.0})
  # The same two steps in fresh processes: the preset's under the allocator the `experiments`
  # commands set, the baseline's under glibc's defaults and no YNNPACK fusion (the program
  # before issue 13's work).
  allocators = results.get("allocators", {})
  tuned, default = allocators.get("glibc-tuned", {}), allocators.get("default", {})
  if "median_s" in tuned and "baseline_median_s" in default:
    opening = lambda name: name[name.index("["):name.index("]")]  # "[explicit" of a row name
    last_timed = lambda entry: [r for r in entry["runs"] if "median_s" in r][-1]  # not an error
    mine = opening(last_timed(tuned)["name"]) + ", glibc-tuned]"
    base = opening(last_timed(default)["baseline_name"]) + ", glibc default, no YNNPACK]"
    ratio = default["baseline_median_s"] / tuned["median_s"]
    out.append({"name": f"train step pairs/s {mine} / {base} (B = {tuned['batch']}, fresh "
                        "processes alternating, same run)",
                "value": ratio, "value_of_minima": default["baseline_min_s"] / tuned["min_s"],
                "goal": ">= 3", "met": ratio >= 3.0})
    # What that bar asks of the FLOP rate: the preset's FLOPs per step done in a third of the
    # baseline's step time, as a fraction of the GEMM rate of the same run.
    flops = [r["flops"] for r in own if r["batch"] == tuned["batch"] and r.get("flops")]
    if flops and peak:
      need = 3.0 * flops[-1] / default["baseline_median_s"] / peak
      out.append({"name": f"train step FLOP/s / GEMM FLOP/s that 3 x {base} would take "
                          f"(B = {tuned['batch']})", "value": need, "goal": "report",
                  "met": None})
    # Above 1, the bar's step time is spent before anything but the convolutions and matmuls
    # runs: it needs faster conv kernels than XLA's own, or fewer conv FLOPs per pair.
    if convs.get("seconds") and convs["batch"] == tuned["batch"]:
      out.append({"name": f"train step's convolutions + matmuls alone / the step time that 3 x "
                          f"{base} would take (B = {tuned['batch']})",
                  "value": convs["seconds"] / (default["baseline_median_s"] / 3.0),
                  "goal": "report", "met": None})
      # What faster conv kernels alone could give: the step with its convolutions and matmuls
      # at the GEMM rate and everything else as it takes now (the step's median less their
      # time alone). Below 3, the bar also needs the rest of the step to shrink.
      if convs.get("flops") and peak:
        rest_s = max(tuned["median_s"] - convs["seconds"], 0.0)
        ceiling_s = rest_s + convs["flops"] / peak
        out.append({"name": f"train step pairs/s with its convolutions + matmuls at the GEMM "
                            f"rate (the rest as measured) / {base} (B = {tuned['batch']})",
                    "value": default["baseline_median_s"] / ceiling_s, "goal": "report",
                    "met": None})
  memory = results.get("memory")
  if memory and memory.get("peak_bytes"):
    out.append({"name": f"{memory['config']} train step B = {memory['batch']} peak memory (GB, "
                        f"{memory['backend']} memory_analysis)",
                "value": memory["peak_bytes"] / 1e9, "goal": "<= 80 GB", "met":
                memory["peak_bytes"] <= 80e9})
  for row in results.get("inference", []):
    if row["pairs"] == 1:
      paper_gpu = results["config"] == "paper" and results["machine"]["backend"] == "gpu"
      out.append({"name": f"inference frames/s ({results['config']}, B = 1)",
                  "value": row["frames_per_s"], "goal": "> 60 (paper, RTX 4090)",
                  "met": row["frames_per_s"] > 60 if paper_gpu else None})
  return out


def markdown_section(results: dict[str, Any]) -> str:
  """The short markdown the README quotes: machine, limits, kernels, stages, step, targets."""
  m = results["machine"]
  lines = [f"Measured {m['date']} on {m['cpu']} ({m['cpu_count']} cores, "
           f"{m['memory_gib']:.0f} GiB), device {m['device_kind']} (backend {m['backend']}), "
           f"allocator {m['allocator']}, jax {m['jax']}; config `{results['config']}`."]
  limits = results.get("limits")
  if limits:
    lines.append(f"Limits: fp32 GEMM {_fmt_num(limits['gemm']['flop_per_s'], 'FLOP/s')} "
                 f"(n = {limits['gemm']['n']}), bandwidth "
                 f"{_fmt_num(limits['bandwidth']['bytes_per_s'], 'B/s')} (read + write).")
  kernel_rows = [r for r in results.get("kernels", []) if r.get("mode") == "fwd+bwd"]
  if kernel_rows:
    lines.append("")
    lines.append(markdown_table(
        ("kernel (fwd + bwd)", "variant", "shape", "median", "p90", "bound", "of bound"),
        [(r["kernel"] + (f" {r['where']}" if r.get("where") else ""), r["variant"],
          r.get("shape", ""), "parity failed" if r.get("skipped") else _fmt_s(r["median_s"]),
          "" if r.get("skipped") else _fmt_s(r["p90_s"]), r.get("bound", ""),
          "" if r.get("fraction_of_bound") is None else f"{100 * r['fraction_of_bound']:.1f} %")
         for r in kernel_rows]))
  step_rows = results.get("stages", []) + results.get("inference", []) + results.get("train", [])
  step_rows += results.get("device_scaling", [])[1:]  # the first is a train row
  if step_rows:
    lines.append("")
    lines.append(markdown_table(
        ("forward stage / step", "median", "p90", "GFLOP", "FLOP/s of GEMM", "throughput"),
        [(r["name"], _fmt_s(r["median_s"]), _fmt_s(r["p90_s"]),
          "-" if not r.get("flops") else f"{r['flops'] / 1e9:.2f}",
          "-" if r.get("fraction_of_gemm") is None else f"{100 * r['fraction_of_gemm']:.1f} %",
          (f"{r['frames_per_s']:.2f} frames/s" if "frames_per_s" in r else
           f"{r['pairs_per_s']:.2f} pairs/s" if "pairs_per_s" in r else ""))
         for r in step_rows]))
  predict = results.get("predict")
  if predict:  # experiments.predict's per-frame path, batch 1
    lines.append("")
    lines.append(f"`experiments.predict` ({predict['input_hw'][0]}x{predict['input_hw'][1]} PNG -> "
                 f"{predict['image_hw'][0]}x{predict['image_hw'][1]}, {predict['frames']} frames, "
                 f"{predict['encodes']} encodes): {predict['frames_per_s']:.1f} frames/s end to "
                 f"end incl. decode, {predict['model_frames_per_s']:.1f} frames/s model only.")
  allocators = results.get("allocators", {})
  timed = {k: v for k, v in allocators.items() if isinstance(v, dict) and "pairs_per_s" in v}
  if timed:
    lines.append("")
    lines.append("Allocators (train section in fresh processes, run alternately; B = "
                 + str(next(iter(timed.values()))["batch"]) + ", pairs/s of the medians): "
                 + ", ".join(f"{k} {v['pairs_per_s']:.2f}" + (
                     f" (baseline step {v['baseline_pairs_per_s']:.2f})"
                     if "baseline_pairs_per_s" in v else "") for k, v in timed.items()) + ".")
  convs = results.get("train_convs", {})
  if convs.get("seconds"):
    lines.append("")
    lines.append(f"Convolutions and matmuls of the train step (B = {convs['batch']}), each timed "
                 f"alone at its shape: {convs['count']} ({convs['distinct']} shapes), "
                 f"{_fmt_s(convs['seconds'])} summed, {convs['flops'] / 1e9:.1f} GFLOP "
                 f"({convs['flop_per_s'] / 1e9:.0f} GFLOP/s).")
  if results.get("targets"):
    lines.append("")
    lines.append(markdown_table(
        ("target (ratios of medians; of minima in brackets)", "measured", "goal", "met"),
        [(t["name"], f"{t['value']:.3g}" + (f" ({t['value_of_minima']:.3g})"
                                           if "value_of_minima" in t else ""), t["goal"],
          "n/a here" if t["met"] is None else ("yes" if t["met"] else "no"))
         for t in results["targets"]]))
  return "\n".join(lines) + "\n"
