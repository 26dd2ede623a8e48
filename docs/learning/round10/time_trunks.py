"""Diagnosis only (tenth round): train-step time of the `cpu` preset with the compact encoder's
basic trunk and with the EfficientNet-Lite0 trunk, timed in alternation in one process.

    PYTHONPATH=. python docs/learning/round10/time_trunks.py
"""

import time

import jax
import numpy as np

from bevodom_jax import config as config_lib
from bevodom_jax.train import sharding, step as train_lib
from experiments.configs import kitti


def batch_for(cfg):
  rng = np.random.default_rng(0)
  b, (h, w) = cfg.train.batch_size, cfg.data.image_hw
  K = np.array([[0.258 * w, 0, w / 2], [0, 0.258 * w, h / 2], [0, 0, 1]], np.float32)
  cam = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.65], [0, 0, 0, 1]], np.float32)
  return {"images": rng.normal(size=(b, 2, h, w, 3)).astype(np.float32),
          "K": np.broadcast_to(K, (b, 3, 3)).copy(),
          "cam_to_ego": np.broadcast_to(cam, (b, 4, 4)).copy(),
          "rel_3dof": np.tile(np.array([[1.5, 0.0, 0.02]], np.float32), (b, 1))}


def main():
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  runs = {}
  for trunk in ("basic", "efficientnet_lite0"):
    cfg = config_lib.apply_overrides(kitti.get_config("cpu"),
                                     [f"model.encoder.compact_trunk={trunk}"])
    state = train_lib.create_train_state(cfg, mesh, train_lib.init_rngs(0)[0])
    step = train_lib.make_train_step(cfg, mesh)
    batch = sharding.host_to_global(batch_for(cfg), mesh, cfg.train.batch_size)
    rng = sharding.put_replicated(train_lib.init_rngs(0)[1], mesh)
    for _ in range(2):  # compile + warm-up
      state, m = step(state, batch, rng)
    jax.block_until_ready(m)
    runs[trunk] = [step, state, batch, rng, []]
  for _ in range(4):  # alternate: 5 steps of each
    for trunk, r in runs.items():
      for _ in range(5):
        t0 = time.perf_counter()
        r[1], m = r[0](r[1], r[2], r[3])
        jax.block_until_ready(m)
        r[4].append(time.perf_counter() - t0)
  base = np.median(runs["basic"][4])
  for trunk, r in runs.items():
    med = np.median(r[4])
    print(f"{trunk}: median {med * 1e3:.0f} ms per step of 8 pairs ({len(r[4])} steps), "
          f"{med / base:.2f} x the basic trunk")


if __name__ == "__main__":
  main()
