"""Where the `cpu` train step's time goes: a per-thunk trace, summed by model part.

  PYTHONPATH=. python docs/learning/round11/profile_step.py [--set KEY=VALUE ...] [--top 30]

Times the AOT-compiled step (8 pairs, state donated and fed back), records three steps with
`jax.profiler` (Perfetto trace), maps each XLA:CPU thunk to the `op_name` of its HLO instruction
(forward or backward: "transpose(" in the name) and prints the milliseconds per step by model part.
Thunks without an op name are listed by their own name. `--by-kind` (2026-12-25) also prints the
milliseconds per thunk kind (the thunk's name without its number: `wrapped_reduce-window`,
`transpose_copy_fusion`, ...) and the costliest reduce-windows with their operand shapes (XLA's
tree-reduction rewrite of large reductions; their fusions carry no op name).

On jax 0.10.2 with the workaround set, most of XLA:CPU's (Eigen) convolutions emit no trace event:
their time is the gap between the step and the summed thunks, not a line of the table. (Before
2026-12-24 this script imported jax first, so it traced XLA's default program, whose convs are
YNNPACK fusions: a different program; with YNNPACK's convolutions on, the step ran at 0.82 x.)
"""

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile
import time

# bevodom_jax before jax: importing it first is what sets the YNNPACK-fusion workaround in
# XLA_FLAGS (bevodom_jax/__init__.py), so the trace is of the program the commands run.
from bevodom_jax import config as config_lib  # isort: skip
from bevodom_jax.bench import benchmark as bench  # isort: skip
import jax
import numpy as np

from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib
from experiments.configs import kitti as presets

STEPS = 3


def main() -> None:
  p = argparse.ArgumentParser()
  p.add_argument("--set", dest="overrides", action="append", default=[])
  p.add_argument("--top", type=int, default=30)
  p.add_argument("--by-kind", action="store_true", help="also the time per thunk kind")
  args = p.parse_args()
  cfg = config_lib.apply_overrides(presets.get_config("cpu"), args.overrides)
  mesh = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  init_rng, dropout_rng = train_lib.init_rngs(cfg.train.seed)
  holder = {"state": train_lib.create_train_state(cfg, mesh, init_rng)}
  batch = bench.train_batch(cfg, 8, mesh)
  rng = jax.device_put(dropout_rng, sharding_lib.replicated(mesh))
  compiled = train_lib.make_train_step(cfg, mesh).lower(holder["state"], batch, rng).compile()
  op_names = {}
  for line in compiled.as_text().splitlines():
    m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = .*?metadata=\{op_name=\"([^\"]+)\"", line)
    if m:
      op_names.setdefault(m.group(1), m.group(2))

  def step():
    holder["state"], metrics = compiled(holder["state"], batch, rng)
    jax.block_until_ready(metrics)

  for _ in range(3):
    step()
  times = []
  for _ in range(8):
    start = time.perf_counter()
    step()
    times.append(time.perf_counter() - start)
  print(f"step: median {1e3 * np.median(times):.1f} ms over {len(times)} (8 pairs)")
  with tempfile.TemporaryDirectory() as trace_dir:
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
      for _ in range(STEPS):
        step()
    with gzip.open(glob.glob(f"{trace_dir}/**/*.json.gz", recursive=True)[0]) as f:
      events = json.load(f)
  thunks = _thunks(events["traceEvents"] if isinstance(events, dict) else events)
  by_part = collections.Counter()
  for name, us in thunks:
    op = op_names.get(name)
    if op is None:
      by_part[f"(no op name) {name}"] += us
      continue
    parts = [q for q in op.split("/") if not q.startswith(("jit(", "jvp(", "transpose("))]
    by_part[("bwd " if "transpose(" in op else "fwd ") + "/".join(parts[:3])] += us
  if args.by_kind:
    _print_by_kind(thunks, compiled.as_text(), args.top)
  total = sum(by_part.values())
  print(f"thunks: {total / STEPS / 1e3:.1f} ms per step (summed; they may overlap)")
  for part, us in by_part.most_common(args.top):
    print(f"{us / STEPS / 1e3:8.2f} ms  {part}")


def _thunks(events) -> list[tuple[str, float]]:
  """(name, microseconds) of each thunk's complete event (not the executor's own)."""
  return [(e.get("name", ""), e.get("dur", 0)) for e in events
          if e.get("ph") == "X" and not e.get("name", "").startswith(("ThunkExecutor", "$"))]


def _print_by_kind(thunks, hlo_text: str, top: int) -> None:
  """Milliseconds per step by thunk kind, then the costliest reduce-windows with their operands."""
  by_kind, by_thunk = collections.Counter(), collections.Counter()
  for name, us in thunks:
    by_kind[re.sub(r"[.\d]+$", "", name)] += us
    by_thunk[name] += us
  print("by thunk kind:")
  for kind, us in by_kind.most_common(top):
    print(f"{us / STEPS / 1e3:8.2f} ms  {kind}")
  shapes, operands = {}, {}
  for line in hlo_text.splitlines():
    m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\w+\[[\d,]*\])", line)
    if m:
      shapes.setdefault(m.group(1), m.group(2))
    m = re.match(r"\s*%(wrapped_reduce-window[.\d]*) = \S+ fusion\(%([\w.\-]+)", line)
    if m:
      operands[m.group(1)] = m.group(2)
  windows = [(us, k) for k, us in by_thunk.items() if k.startswith("wrapped_reduce-window")]
  print("costliest reduce-windows (output <- operand):")
  for us, name in sorted(windows, reverse=True)[:top]:
    print(f"{us / STEPS / 1e3:8.2f} ms  {name}  {shapes.get(name, '?')} <- "
          f"{shapes.get(operands.get(name, ''), '?')}")


if __name__ == "__main__":
  main()
