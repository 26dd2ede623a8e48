"""The `cpu` train step's large reductions, each timed alone, and the bias gradients as GEMVs.

  PYTHONPATH=. python docs/learning/round18/reductions.py [--set KEY=VALUE ...]

Traces the train step (8 pairs, the "columns" splat's fast branch only, dead code removed),
collects every live `reduce_sum` of >= 200k elements that shrinks its operand >= 16 x
(GroupNorm statistics, bias gradients, the correlation's channel sums, ...), compiles each alone
at its shape and times it (median of >= 15 calls). Where the reduced axes lead (a bias gradient:
sum over batch and pixels), it also times the same sum as one GEMV, `ones[M] @ x[M, C]`
(XLA:CPU rewrites a large reduce as a reduce-window tree; a GEMV runs at the copy bandwidth).
Prints each distinct reduction with its count and the model part of one of its sites, then the
sums.
"""

import argparse

# bevodom_jax before jax: it sets the commands' XLA flag (bevodom_jax/__init__.py).
from bevodom_jax import config as config_lib  # isort: skip
from bevodom_jax.bench import benchmark as bench  # isort: skip
import jax.numpy as jnp
import numpy as np

from bevodom_jax.train import sharding as sharding_lib
from experiments.configs import kitti as presets


def _median_ms(fn, *args) -> float:
  compiled = bench.compile_aot(fn, *args)
  return bench.time_calls(lambda: compiled(*args), budget_s=0.05, min_iters=15)["median_s"] * 1e3


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--set", dest="overrides", action="append", default=[])
  args = parser.parse_args()
  cfg = config_lib.apply_overrides(presets.get_config("cpu"), args.overrides)
  mesh = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  closed = bench.train_step_jaxpr(cfg, mesh, 8, taken_branch=True)
  live, _ = bench.live_ops(closed, ("reduce_sum",))
  large = [(e, count) for e, count in live
           if (n := int(np.prod(e.invars[0].aval.shape))) >= 200_000
           and 16 * int(np.prod(e.outvars[0].aval.shape)) <= n]
  large.sort(key=lambda ec: -np.prod(ec[0].invars[0].aval.shape) * ec[1])
  total_reduce = total_best = 0.0
  for e, count in large:
    shape, axes = tuple(e.invars[0].aval.shape), tuple(e.params["axes"])
    x = jnp.asarray(np.random.default_rng(0).standard_normal(shape).astype(np.float32))
    t_reduce = _median_ms(lambda x, axes=axes: jnp.sum(x, axis=axes), x)
    t_gemv = None
    if axes == tuple(range(len(axes))):  # reduced axes lead: ones[M] @ x[M, C]
      ones = jnp.ones((int(np.prod(shape[:len(axes)])),), jnp.float32)
      t_gemv = _median_ms(lambda o, x: o @ x.reshape(o.shape[0], -1), ones, x)
    total_reduce += count * t_reduce
    total_best += count * min(t_reduce, t_gemv or t_reduce)
    gemv = f"gemv {t_gemv:6.2f} ms" if t_gemv is not None else " " * 14
    print(f"{count:3d} x {str(shape):22s} axes {str(axes):10s} reduce {t_reduce:6.2f} ms  {gemv}  "
          f"{str(e.source_info.name_stack)[-60:]}")
  print(f"{sum(c for _, c in large)} reductions: {total_reduce:.1f} ms summed alone, "
        f"{total_best:.1f} ms with the GEMV where it is faster")


if __name__ == "__main__":
  main()
