"""Diagnosis only (tenth round): train-step time of the `cpu` preset with the compact encoder's
basic trunk and with the EfficientNet-Lite0 trunk, timed in alternation in one process by the
benchmark's own `bench_train_steps_alternating`.

    PYTHONPATH=. python docs/learning/round10/time_trunks.py
"""

from bevodom_jax import config as config_lib
from bevodom_jax.bench import benchmark
from bevodom_jax.train import sharding
from experiments.configs import kitti


def main():
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  cfgs = [config_lib.apply_overrides(kitti.get_config("cpu"), [f"model.encoder.compact_trunk={t}"])
          for t in ("basic", "efficientnet_lite0")]
  rows = benchmark.bench_train_steps_alternating(cfgs, mesh, cfgs[0].train.batch_size,
                                                 budget_s=30.0, rounds=3)
  for cfg, row in zip(cfgs, rows):
    print(f"{cfg.model.encoder.compact_trunk}: median {row['median_s'] * 1e3:.0f} ms per step of "
          f"{row['batch']} pairs ({row['iterations']} steps), "
          f"{row['median_s'] / rows[0]['median_s']:.2f} x the basic trunk")


if __name__ == "__main__":
  main()
