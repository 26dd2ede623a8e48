"""Train step of the `cpu` preset (B = 8) under XLA:CPU flag sets, in fresh processes, alternating.

  PYTHONPATH=. python docs/learning/round11/xla_flags.py [--rounds 2] [--budget 20]

XLA reads XLA_FLAGS once at start-up, so each flag set runs `bench_train_step` in its own
interpreter; the sets alternate (A B C .. A B C ..) so that load from other processes hits all of
them. Every set keeps the YNNPACK-fusion workaround (DESIGN.md "Known backend bugs"). Prints one
JSON line per run and the median per set with its ratio to the first set.
"""

import argparse
import json
import os
import subprocess
import sys

import numpy as np

BASE = "--xla_cpu_experimental_ynn_fusion_type="
SETS = ("", "--xla_cpu_use_onednn=true", "--xla_cpu_use_xnnpack=true",
        "--xla_cpu_enable_concurrency_optimized_scheduler=true",
        "--xla_cpu_experimental_onednn_custom_call=true")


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
  p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  args = p.parse_args()
  if args.child:
    _child(args.budget)
    return
  medians: dict[str, list[float]] = {s: [] for s in SETS}
  minima: dict[str, list[float]] = {s: [] for s in SETS}
  for _ in range(args.rounds):
    for extra in SETS:
      env = dict(os.environ, XLA_FLAGS=f"{BASE} {extra}".strip())
      done = subprocess.run([sys.executable, __file__, "--child", "--budget", str(args.budget)],
                            env=env, capture_output=True, text=True, check=True)
      row = json.loads(done.stdout.strip().splitlines()[-1])
      medians[extra].append(row["median_s"])
      minima[extra].append(row["min_s"])
      print(json.dumps({"flags": extra or "(none)", **row}), flush=True)
  # Minima as well: on a shared machine one slow turn moves a median of two turns a lot.
  first, first_min = float(np.median(medians[SETS[0]])), min(minima[SETS[0]])
  for extra in SETS:
    median, fastest = float(np.median(medians[extra])), min(minima[extra])
    print(f"{extra or '(none)':56s} median {1e3 * median:7.1f} ms ({first / median:.3f} x), "
          f"min {1e3 * fastest:7.1f} ms ({first_min / fastest:.3f} x the first set)")


if __name__ == "__main__":
  main()
