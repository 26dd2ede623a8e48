"""Subprocess entry of tests/test_resume.py and tests/test_multihost.py: one training run of the
test config with the deterministic synthetic batches of `_train_testlib`.

    python tests/_train_worker.py --workdir DIR [--set key=value ...] [--block-at N --marker F]
        [--coordinator-address 127.0.0.1:PORT --num-processes P --process-id I]

Prints `SUMMARY <json>` at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--workdir", required=True)
  parser.add_argument("--set", action="append", default=[])
  parser.add_argument("--block-at", type=int, default=-1)
  parser.add_argument("--marker", default="")
  parser.add_argument("--coordinator-address", default="")
  parser.add_argument("--num-processes", type=int, default=-1)
  parser.add_argument("--process-id", type=int, default=-1)
  args = parser.parse_args()

  import _train_testlib as lib

  overrides = list(args.set)
  if args.coordinator_address:
    overrides += [f"mesh.coordinator_address={args.coordinator_address}",
                  f"mesh.num_processes={args.num_processes}", f"mesh.process_id={args.process_id}"]
  cfg = lib.test_config(*overrides)

  from bevodom_jax.train import distributed

  distributed.initialize(cfg.mesh, timeout_s=120)  # before any JAX computation
  import jax

  from bevodom_jax.train import loop as train_loop

  factory = lib.batch_factory(cfg, process_index=jax.process_index(),
                              process_count=jax.process_count(), block_at=args.block_at,
                              block_marker=args.marker)
  summary = train_loop.train_and_evaluate(cfg, args.workdir, train_iter_factory=factory,
                                          progress=False)
  print("SUMMARY " + json.dumps(summary), flush=True)
  distributed.shutdown()


if __name__ == "__main__":
  main()
