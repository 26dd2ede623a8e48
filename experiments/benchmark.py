"""Offline JIT benchmark: the machine's limits, kernel variants, model stages, train step.

    python -m experiments.benchmark [--config NAME] [--batch N ...] [--devices N] [--json OUT]
                                    [--markdown OUT] [--only SECTION ...] [--budget SECONDS]

Everything is AOT-compiled (`jit(...).lower(...).compile()`, timed on its own), warmed up and
timed with `block_until_ready`: median and p90, `cost_analysis()` FLOPs and bytes,
`memory_analysis()` peak. See `bevodom_jax/bench/benchmark.py` and README "Benchmarks".

Sections (`--only`, default all): limits (fp32 GEMM FLOP/s, copy bandwidth), kernels (lift-splat
splats and correlation forms, parity-checked before timing, at the `--kernel-config` shapes),
stages (the model's own: image encoder + depth distribution, lift-splat + BEV conv, correlation,
decoder, and the refinement where the preset has it), inference (frames/s), predict (`experiments.predict`'s per-frame path on synthetic
KITTI-size PNGs: frames/s end to end incl. decode, and model only), train (pairs/s), scaling
(train step vs `--batch` values and vs 1, 2, 4, .. `--devices`), convs (every convolution and
matmul of the train step timed alone at its shape, summed: what the step would take if nothing
else cost anything), memory (`--memory-config` train
step at `--memory-batch`, shape-only compile), allocators (Linux CPU: the train section in
fresh processes with glibc's default malloc, with the tunables the `experiments` commands set
(`bevodom_jax.allocator`) and with tcmalloc preloaded, in alternating turns).

Like the other commands, this one re-executes itself with `bevodom_jax.allocator`'s glibc
tunables (opt out: `BEVODOM_MALLOC=system`), so the in-process rows run with them.

`--devices N` sets `--xla_force_host_platform_device_count=N` before JAX starts (on CPU the
devices are simulated: the scaling shows the overhead only). The default run takes ~15 minutes
on a 2-core CPU.

GPU (paper numbers, frames/s beside the paper's > 60 fps on an RTX 4090):
    python -m experiments.benchmark --config paper --batch 16 --only limits kernels stages \
        inference train convs memory --json runs/benchmark-gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from bevodom_jax import allocator  # noqa: E402  (sets XLA flags before JAX starts; no JAX import)

if __name__ == "__main__":
  allocator.reexec_with_tuned_malloc()  # glibc reads its malloc tunables at exec only

# Neither imports JAX (it must start after `--devices` is set); bevodom_jax sets its XLA flags.
from bevodom_jax import io_utils
from experiments.configs import kitti as presets

_SECTIONS = ("limits", "kernels", "stages", "inference", "predict", "train", "scaling", "convs",
             "memory", "allocators")


def parse_args(argv=None) -> argparse.Namespace:
  parser = argparse.ArgumentParser(prog="python -m experiments.benchmark",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--config", default=None,
                      help="preset for stages/inference/train (default: cpu on CPU, else paper)")
  parser.add_argument("--batch", type=int, nargs="+", default=None,
                      help="global train batch(es) in pairs (default: the preset's batch_size)")
  parser.add_argument("--devices", type=int, default=1,
                      help="mesh size of the train rows; on CPU also the simulated device count")
  parser.add_argument("--only", nargs="+", choices=_SECTIONS, default=None, metavar="SECTION",
                      help=f"sections to run (default all): {' '.join(_SECTIONS)}")
  parser.add_argument("--budget", type=float, default=1.5,
                      help="timed seconds per row (at least 3 calls; 2 when one call is slower)")
  parser.add_argument("--kernel-config", default="paper", help="preset of the kernel shapes")
  parser.add_argument("--kernel-images", type=int, default=8,
                      help="lift-splat images per call (correlation: half as many pairs)")
  parser.add_argument("--memory-config", default="paper")
  parser.add_argument("--memory-batch", type=int, default=16)
  parser.add_argument("--json", default=None, help="write the results here (atomic)")
  parser.add_argument("--markdown", default=None, help="write the README section here (atomic)")
  args = parser.parse_args(argv)
  if args.devices < 1:
    parser.error(f"--devices: expected >= 1, got {args.devices}")
  if args.budget <= 0:
    parser.error(f"--budget: expected > 0, got {args.budget}")
  if args.batch and any(b < 1 for b in args.batch):
    parser.error(f"--batch: expected positive batches, got {args.batch}")
  return args


def _set_device_count(devices: int) -> None:
  """Simulated host devices; must happen before JAX starts (bevodom_jax adds its own flag)."""
  if "jax" in sys.modules:
    raise RuntimeError("experiments.benchmark: --devices must be set before JAX is imported")
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
           if not f.startswith("--xla_force_host_platform_device_count")]
  if devices > 1:
    flags.append(f"--xla_force_host_platform_device_count={devices}")
  os.environ["XLA_FLAGS"] = " ".join(flags)


def _allocator_runner(config: str, batch: int, budget_s: float, env_changes: dict) -> dict:
  """The train section alone in a fresh interpreter, its environment changed by `env_changes`
  (None: unset); returns {"train": its rows, "allocator": what it ran with}."""
  cache = os.path.join(tempfile.gettempdir(), "bevodom_benchmark_jax_cache")
  with tempfile.TemporaryDirectory() as tmp:
    out = os.path.join(tmp, "train.json")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    for key, value in env_changes.items():
      if value is None:
        env.pop(key, None)
      else:
        env[key] = value
    cmd = [sys.executable, "-m", "experiments.benchmark", "--config", config, "--batch",
           str(batch), "--only", "train", "--budget", str(budget_s), "--json", out]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
      return {"error": f"exit {done.returncode}: {done.stderr[-2000:]}"}
    with open(out) as f:
      result = json.load(f)
  return {"train": result["train"], "allocator": result["machine"]["allocator"]}


def main(argv=None) -> int:
  args = parse_args(argv)
  _set_device_count(args.devices)
  import jax  # only now: the device count above must be set before JAX starts

  from bevodom_jax.bench import benchmark

  config = args.config or ("cpu" if jax.default_backend() == "cpu" else "paper")
  opts = benchmark.Options(
      config=config, batches=tuple(args.batch or ()), devices=args.devices,
      sections=tuple(args.only or benchmark.SECTIONS), budget_s=args.budget,
      kernel_config=args.kernel_config, kernel_images=args.kernel_images,
      memory_config=args.memory_config, memory_batch=args.memory_batch)
  results = benchmark.run_benchmark(opts, get_config=presets.get_config,
                                    log=lambda s: print(s, flush=True),
                                    allocator_runner=_allocator_runner)
  markdown = benchmark.markdown_section(results)
  print("\n" + markdown)
  if args.json:
    io_utils.write_atomic(args.json, json.dumps(results, indent=1, default=str) + "\n")
  if args.markdown:
    io_utils.write_atomic(args.markdown, markdown)
  return 0


if __name__ == "__main__":
  sys.exit(main())
