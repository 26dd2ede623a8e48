"""What the training stream costs the `cpu` step: the same compiled step fed one batch already
on the device while the input pipeline is idle, then fed the stream as `train_and_evaluate`
feeds it (`train_dataset`, `host_to_global`) for longer than one epoch's group decodes.

  PYTHONPATH=. python docs/learning/round18/loop_overhead.py [--set data.frame_cache_mb=0]

The stream decodes each group of frames (PNG + resize, `data.shuffle_buffer` frames) once per
epoch on tf.data's threads, in the background while the previous group's pairs are consumed,
so an alternation of short turns would charge that work to whichever turn is running. Here the
device-batch phases run after a pause that lets the pipeline fill its buffers and go idle, and
each stream phase is about one epoch of the default world (545 steps): the first decodes every
frame; the second decodes every frame again without the frame cache (`data.frame_cache_mb=0`)
and none with it. Needs the rendered default world
(`python -m experiments.kitti` renders and packs it; or `--set data.tfrecord_root=DIR`).
"""

import argparse
import time

# bevodom_jax before jax: it sets the commands' XLA flag (bevodom_jax/__init__.py).
from bevodom_jax import config as config_lib  # isort: skip
import jax
import numpy as np

from bevodom_jax.data import input_pipeline
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib
from experiments import kitti as kitti_cmd
from experiments.configs import kitti as presets


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--config", default="cpu")
  p.add_argument("--set", action="append", default=[])
  p.add_argument("--device-steps", type=int, default=60)
  p.add_argument("--stream-steps", type=int, default=545, help="steps per stream phase")
  p.add_argument("--stream-phases", type=int, default=2)
  p.add_argument("--block", type=int, default=50, help="print the stream's ms/step per block")
  p.add_argument("--idle-s", type=float, default=30.0, help="pause before a device-batch phase")
  args = p.parse_args()
  cfg, _ = kitti_cmd.prepare_data(config_lib.apply_overrides(presets.get_config(args.config),
                                                             args.set))
  mesh = sharding_lib.make_mesh(cfg.mesh)
  init_rng, rng = train_lib.init_rngs(0)
  state = train_lib.create_train_state(cfg, mesh, init_rng)
  rng = sharding_lib.put_replicated(rng, mesh)
  B = cfg.train.batch_size
  it = input_pipeline.train_dataset(cfg.data.tfrecord_root, cfg.data, global_batch=B, seed=0)
  print(f"{it.examples_per_epoch} pairs per epoch ({it.examples_per_epoch // B} steps), "
        f"groups of {it.plan.group_frames} frames", flush=True)

  def next_batch():
    return sharding_lib.host_to_global(train_lib.select_batch(next(it), train_lib.TRAIN_KEYS),
                                       mesh, B)

  fixed = next_batch()
  compiled = train_lib.make_train_step(cfg, mesh).lower(state, fixed, rng).compile()
  state, m = compiled(state, fixed, rng)
  jax.block_until_ready(m)

  def device_phase():
    nonlocal state
    time.sleep(args.idle_s)
    t0 = time.perf_counter()
    for _ in range(args.device_steps):
      state, m = compiled(state, fixed, rng)
    jax.block_until_ready(m)
    ms = (time.perf_counter() - t0) / args.device_steps * 1e3
    print(f"device batch, pipeline idle: {ms:.1f} ms/step", flush=True)
    return ms

  device = [device_phase()]
  stream = []
  for phase in range(args.stream_phases):
    t0 = tb = time.perf_counter()
    for k in range(1, args.stream_steps + 1):
      state, m = compiled(state, next_batch(), rng)
      if k % args.block == 0:
        jax.block_until_ready(m)
        now = time.perf_counter()
        print(f"  stream steps {k - args.block + 1}-{k}: "
              f"{(now - tb) / args.block * 1e3:.1f} ms/step", flush=True)
        tb = now
    jax.block_until_ready(m)
    stream.append((time.perf_counter() - t0) / args.stream_steps * 1e3)
    print(f"stream phase {phase + 1}: {stream[-1]:.1f} ms/step over {args.stream_steps} steps",
          flush=True)
    device.append(device_phase())
  ref = float(np.mean(device))
  print(f"frame cache {'on' if it.frame_cache else 'off'} ({it.frame_cache_mb} MiB); device "
        f"batch {', '.join(f'{d:.1f}' for d in device)} ms; stream / device batch: "
        f"{', '.join(f'{x / ref:.3f}' for x in stream)} (phases)")

if __name__ == "__main__":
  main()
