"""Train step of the `cpu` preset (B = 8) under XLA:CPU flag sets, in fresh processes, alternating.

  PYTHONPATH=. python docs/learning/round11/xla_flags.py [--rounds 2] [--budget 20]

XLA reads XLA_FLAGS once at start-up, so each flag set runs `bench_train_step` in its own
interpreter; the sets alternate (A B C .. A B C ..) so that load from other processes hits all of
them. A set is the YNNPACK fusion kinds (`--xla_cpu_experimental_ynn_fusion_type`; the first
set's are the commands', DESIGN.md "Known backend bugs") and other flags; `--sets I,J` picks
some. Prints one JSON line per run and the median per set with its ratio to the first set.
"""

import argparse
import json
import os
import subprocess
import sys

import numpy as np

from bevodom_jax import YNN_FLAG, YNN_FUSION_TYPES as COMMANDS_YNN  # no JAX import
SETS = ((COMMANDS_YNN, ""), ("", ""), ("individual_convolution", ""),
        ("individual_dot,individual_convolution", ""),
        (COMMANDS_YNN, "--xla_cpu_enable_concurrency_optimized_scheduler=true"),
        (COMMANDS_YNN, "--xla_cpu_use_onednn=true"), (COMMANDS_YNN, "--xla_cpu_use_xnnpack=true"),
        (COMMANDS_YNN, "--xla_cpu_experimental_onednn_custom_call=true"))


def _flags(ynn: str, extra: str) -> str:
  return f"{YNN_FLAG}{ynn} {extra}".strip()


def _child(budget_s: float) -> None:
  from bevodom_jax import config as config_lib
  from bevodom_jax.bench import benchmark
  from bevodom_jax.train import sharding
  from experiments.configs import kitti as presets
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  row = benchmark.bench_train_step(presets.get_config("cpu"), mesh, 8, budget_s=budget_s)
  print(json.dumps({"median_s": row["median_s"], "min_s": row["min_s"],
                    "iterations": row["iterations"], "finite": row["finite"]}))


def main() -> None:
  p = argparse.ArgumentParser()
  p.add_argument("--rounds", type=int, default=2)
  p.add_argument("--budget", type=float, default=20.0)
  p.add_argument("--sets", default=",".join(str(i) for i in range(len(SETS))),
                  help="indices into SETS, comma-separated (the first is the reference)")
  p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  args = p.parse_args()
  if args.child:
    _child(args.budget)
    return
  sets = [_flags(*SETS[int(i)]) for i in args.sets.split(",")]
  medians: dict[str, list[float]] = {s: [] for s in sets}
  minima: dict[str, list[float]] = {s: [] for s in sets}
  for _ in range(args.rounds):
    for extra in sets:
      env = dict(os.environ, XLA_FLAGS=extra)
      done = subprocess.run([sys.executable, __file__, "--child", "--budget", str(args.budget)],
                            env=env, capture_output=True, text=True, check=True)
      row = json.loads(done.stdout.strip().splitlines()[-1])
      medians[extra].append(row["median_s"])
      minima[extra].append(row["min_s"])
      print(json.dumps({"flags": extra, **row}), flush=True)
  # Minima as well: on a shared machine one slow turn moves a median of two turns a lot.
  first, first_min = float(np.median(medians[sets[0]])), min(minima[sets[0]])
  for extra in sets:
    median, fastest = float(np.median(medians[extra])), min(minima[extra])
    print(f"{extra:96s} median {1e3 * median:7.1f} ms ({first / median:.3f} x), "
          f"min {1e3 * fastest:7.1f} ms ({first_min / fastest:.3f} x the first set)")


if __name__ == "__main__":
  main()
