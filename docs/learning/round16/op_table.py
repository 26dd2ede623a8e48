"""The `cpu` train step's convolutions and matmuls, each timed alone, beside the whole step.

  PYTHONPATH=. python docs/learning/round16/op_table.py [--set KEY=VALUE ...] [--top 25]

Traces the train step (8 pairs, the "columns" splat's fast branch only, dead code removed),
collects every `conv_general_dilated` and `dot_general` of the forward and backward passes
(>= 20 MFLOP), compiles each alone with the same shapes and parameters and times it (median of
7 calls), and times the whole compiled step in the same process, the two in alternating turns.
The sum of the ops alone is roughly what the step would cost if nothing else took time and each
op ran as fast inside the step as on its own (in the step XLA may fuse an op's producers, and
its buffers are warmer or colder). Prints the ops by total time, then the sums.

bevodom_jax is imported before jax, so the program is the one the commands run (its XLA:CPU flag).
"""

import argparse
import time

from bevodom_jax import config as config_lib  # isort: skip
from bevodom_jax.bench import benchmark as bench  # isort: skip
import jax
import jax.numpy as jnp
import numpy as np

from bevodom_jax.train import sharding as sharding_lib
from experiments.configs import kitti as presets

MIN_FLOPS = 2e7
def _flops(eqn) -> float:
  out = eqn.outvars[0].aval.shape
  if eqn.primitive.name == "dot_general":
    (lhs_contract, _), _ = eqn.params["dimension_numbers"]
    return 2.0 * np.prod(out) * np.prod([eqn.invars[0].aval.shape[i] for i in lhs_contract])
  rhs, spec = eqn.invars[1].aval.shape, eqn.params["dimension_numbers"].rhs_spec
  return 2.0 * np.prod(out) * np.prod([rhs[i] for i in spec[2:]]) * rhs[spec[1]]


def _describe(eqn) -> str:
  shapes = " x ".join(str(tuple(v.aval.shape)) for v in eqn.invars)
  out = tuple(eqn.outvars[0].aval.shape)
  if eqn.primitive.name == "dot_general":
    return f"dot  {shapes} -> {out}"
  p = eqn.params
  extra = []
  if tuple(p["window_strides"]) != (1, 1):
    extra.append(f"stride {tuple(p['window_strides'])}")
  if tuple(p["lhs_dilation"]) != (1, 1):
    extra.append(f"lhs dil {tuple(p['lhs_dilation'])}")
  if tuple(p["rhs_dilation"]) != (1, 1):
    extra.append(f"rhs dil {tuple(p['rhs_dilation'])}")
  return f"conv {shapes} -> {out} pad {tuple(map(tuple, p['padding']))} {' '.join(extra)}"


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--set", dest="overrides", action="append", default=[])
  parser.add_argument("--top", type=int, default=25)
  args = parser.parse_args()
  cfg = config_lib.apply_overrides(presets.get_config("cpu"), args.overrides)
  mesh = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  # Dead code removed, as XLA does.
  live, _ = bench.train_step_convs_and_dots(cfg, mesh, cfg.train.batch_size, taken_branch=True)
  rng = np.random.default_rng(0)
  ops = []
  for eqn, count in live:
    if _flops(eqn) < MIN_FLOPS:
      continue
    operands = [jnp.asarray(rng.standard_normal(v.aval.shape).astype(v.aval.dtype))
                for v in eqn.invars]
    fn = jax.jit(lambda *a, eqn=eqn: eqn.primitive.bind(*a, **eqn.params))
    jax.block_until_ready(fn(*operands))
    ops.append({"eqn": eqn, "count": count, "fn": fn, "args": operands, "times": []})
  call, _ = bench._prepare_train_step(cfg, mesh, cfg.train.batch_size, taken_branch=True)
  for _ in range(3):
    jax.block_until_ready(call())
  step_times = []
  for _ in range(3):  # alternating turns: the step, then every op
    for _ in range(4):
      start = time.perf_counter()
      jax.block_until_ready(call())
      step_times.append(time.perf_counter() - start)
    for op in ops:
      for _ in range(3):
        start = time.perf_counter()
        jax.block_until_ready(op["fn"](*op["args"]))
        op["times"].append(time.perf_counter() - start)
  for op in ops:
    op["median_s"] = float(np.median(op["times"]))
    op["total_s"] = op["median_s"] * op["count"]
  ops.sort(key=lambda op: -op["total_s"])
  print(f"{'ms/step':>8} {'n':>2} {'ms each':>8} {'GFLOP/s':>8}  op")
  for op in ops[:args.top]:
    rate = _flops(op["eqn"]) / op["median_s"] / 1e9
    print(f"{1e3 * op['total_s']:8.2f} {op['count']:2d} {1e3 * op['median_s']:8.2f} "
          f"{rate:8.0f}  {_describe(op['eqn'])}")
  convs = sum(op["total_s"] for op in ops if op["eqn"].primitive.name == "conv_general_dilated")
  dots = sum(op["total_s"] for op in ops if op["eqn"].primitive.name == "dot_general")
  flops = sum(_flops(op["eqn"]) * op["count"] for op in ops)
  step = float(np.median(step_times))
  print(f"convs alone {1e3 * convs:.1f} ms + dots alone {1e3 * dots:.1f} ms = "
        f"{1e3 * (convs + dots):.1f} ms ({flops / 1e9:.2f} GFLOP, {len(ops)} distinct ops); "
        f"the whole step {1e3 * step:.1f} ms (median of {len(step_times)}, min "
        f"{1e3 * min(step_times):.1f})")


if __name__ == "__main__":
  main()
