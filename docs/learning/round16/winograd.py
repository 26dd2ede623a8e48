"""Winograd F(2x2, 3x3) and F(4x4, 3x3) against XLA:CPU's own 3x3 convolutions, per shape.

  PYTHONPATH=. python docs/learning/round16/winograd.py [--set KEY=VALUE ...]

A lever measured for issue 13 and not kept (DESIGN.md "Benchmarks and kernel defaults"). The
shapes are those of every stride-1 3x3 convolution with a (3, 3, C, O) kernel in the `cpu` train
step (8 pairs, dead code removed), run as 'SAME' convolutions. The Winograd form (Lavin & Gray
2016) writes the convolution as an input transform of overlapping (m + 2)^2 tiles, (m + 2)^2
batched GEMMs against the transformed kernel and an output transform: (m + 2)^2 / m^2 products
per output pixel and channel pair instead of 9 (2.25 x fewer for m = 2, 4 x for m = 4). Its
custom VJP: the input gradient is the same Winograd convolution of the padded cotangent with the
flipped kernel, the kernel gradient the transformed input against the cotangent's transposed
output transform, one GEMM per tile position, transformed back. Each form's values and both
gradients are compared with `lax.conv_general_dilated` (max error over max value), then forward
and forward + backward are timed alternately (median of 5 turns).

bevodom_jax is imported before jax, so XLA runs with the commands' flags.
"""

import argparse
import time

from bevodom_jax import config as config_lib  # isort: skip
from bevodom_jax.bench import benchmark as bench  # isort: skip
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from bevodom_jax.train import sharding as sharding_lib
from experiments.configs import kitti as presets

# B^T, G, A^T of F(m x m, 3 x 3) (Lavin & Gray, "Fast Algorithms for Convolutional Neural
# Networks", 2016).
TRANSFORMS = {
    2: dict(BT=[[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]],
            G=[[1, 0, 0], [.5, .5, .5], [.5, -.5, .5], [0, 0, 1]],
            AT=[[1, 1, 1, 0], [0, 1, -1, -1]]),
    4: dict(BT=[[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0],
                [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]],
            G=[[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
               [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]],
            AT=[[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0],
                [0, 1, -1, 8, -8, 1]]),
}
DIMS = ("NHWC", "HWIO", "NHWC")


def _combine(matrix, parts):
  """[sum_i matrix[a][i] * parts[i] for each row a], skipping zero coefficients."""
  out = []
  for row in matrix:
    terms = [p if c == 1 else -p if c == -1 else c * p for c, p in zip(row, parts) if c != 0]
    out.append(sum(terms[1:], terms[0]))
  return out


def _input_transform(xp, m, ty, tx):
  """B^T d B of every (m + 2)^2 tile (stride m) of `xp [N, H, W, C]` -> [(m + 2)^2, P, C]."""
  bt = TRANSFORMS[m]["BT"]

  def tiles(x, axis, n):
    return [lax.slice_in_dim(x, i, i + m * (n - 1) + 1, stride=m, axis=axis) for i in range(m + 2)]

  rows = _combine(bt, tiles(xp, 1, ty))
  v = [t for r in rows for t in _combine(bt, tiles(r, 2, tx))]
  return jnp.stack(v).reshape(len(v), -1, xp.shape[-1])


def _output_transform(prod, m, n, ty, tx):
  """A^T M A of every tile: [(m + 2)^2, P, O] -> [N, m ty, m tx, O]."""
  a, at = m + 2, TRANSFORMS[m]["AT"]
  prod = prod.reshape(a, a, n, ty, tx, prod.shape[-1])
  rows = _combine(at, [prod[i] for i in range(a)])
  y = jnp.stack([jnp.stack(_combine(at, [r[j] for j in range(a)])) for r in rows])
  return y.transpose(2, 3, 0, 4, 1, 5).reshape(n, m * ty, m * tx, -1)


def _output_transform_t(g, m, ty, tx):
  """The transpose of `_output_transform`: [N, m ty, m tx, O] -> [(m + 2)^2, P, O]."""
  a = np.array(TRANSFORMS[m]["AT"]).T.tolist()
  g = g.reshape(g.shape[0], ty, m, tx, m, g.shape[-1])
  rows = _combine(a, [g[:, :, k] for k in range(m)])
  dm = [t for r in rows for t in _combine(a, [r[:, :, :, k] for k in range(m)])]
  return jnp.stack(dm).reshape(len(dm), -1, g.shape[-1])


def _kernel_transform(w, m):
  g = np.array(TRANSFORMS[m]["G"], np.float32)
  return jnp.einsum("ai,bj,ijco->abco", g, g, w).reshape(-1, *w.shape[2:])


def _tiling(xp, m):
  """(ho, wo, ty, tx, pad) of a VALID 3x3 conv over `xp`: its output size, the tiles of m x m
  outputs that cover it, and the zero padding (bottom / right) of `xp` or of a cotangent of the
  output to whole tiles."""
  ho, wo = xp.shape[1] - 2, xp.shape[2] - 2
  ty, tx = -(-ho // m), -(-wo // m)
  return ho, wo, ty, tx, ((0, 0), (0, m * ty - ho), (0, m * tx - wo), (0, 0))


def winograd_same(m: int):
  """A 'SAME' stride-1 3x3 convolution (NHWC, HWIO) in the Winograd form F(m x m, 3 x 3)."""

  def valid(xp, w):
    ho, wo, ty, tx, pad = _tiling(xp, m)
    v = _input_transform(jnp.pad(xp, pad), m, ty, tx)
    prod = lax.dot_general(v, _kernel_transform(w, m), (((2,), (1,)), ((0,), (0,))))
    return _output_transform(prod, m, xp.shape[0], ty, tx)[:, :ho, :wo]

  conv = jax.custom_vjp(valid)

  def fwd(xp, w):
    return conv(xp, w), (xp, w)

  def bwd(res, g):
    xp, w = res
    _, _, ty, tx, pad = _tiling(xp, m)
    dxp = conv(jnp.pad(g, ((0, 0), (2, 2), (2, 2), (0, 0))),
               jnp.transpose(w[::-1, ::-1], (0, 1, 3, 2)))
    # The transformed input is recomputed, not saved: it is 2.25-4 x the input's size.
    v = _input_transform(jnp.pad(xp, pad), m, ty, tx)
    dm = _output_transform_t(jnp.pad(g, pad), m, ty, tx)
    du = lax.dot_general(v, dm, (((1,), (1,)), ((0,), (0,))))
    gm = np.array(TRANSFORMS[m]["G"], np.float32)
    dw = jnp.einsum("ai,bj,abco->ijco", gm, gm, du.reshape(m + 2, m + 2, *w.shape[2:]))
    return dxp, dw

  conv.defvjp(fwd, bwd)
  return lambda x, w: conv(jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0))), w)


def xla_same(x, w):
  return lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=DIMS)


def step_shapes(cfg) -> list[tuple[int, ...]]:
  """(N, H, W, C, O) of the train step's stride-1 3x3 convolutions with a (3, 3, C, O) kernel."""
  mesh = sharding_lib.make_mesh(config_lib.MeshConfig(num_devices=1))
  live, _ = bench.train_step_convs_and_dots(cfg, mesh, cfg.train.batch_size, taken_branch=True)
  shapes = set()
  for eqn, _ in live:
    p = eqn.params
    if eqn.primitive.name != "conv_general_dilated" or tuple(p["window_strides"]) != (1, 1):
      continue
    if any(d != 1 for d in (*p["lhs_dilation"], *p["rhs_dilation"])):
      continue
    lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
    if rhs[:2] == (3, 3) and rhs[2] == lhs[3]:
      shapes.add((*lhs, rhs[3]))
  return sorted(shapes, key=lambda s: -np.prod(s))


def main() -> None:
  parser = argparse.ArgumentParser()
  parser.add_argument("--set", dest="overrides", action="append", default=[])
  args = parser.parse_args()
  cfg = config_lib.apply_overrides(presets.get_config("cpu"), args.overrides)
  rng = np.random.default_rng(0)
  forms = {"xla": xla_same, "F(2,3)": winograd_same(2), "F(4,3)": winograd_same(4)}
  for n, h, wd, c, o in step_shapes(cfg):
    x = jnp.asarray(rng.standard_normal((n, h, wd, c)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((3, 3, c, o)) / np.sqrt(9 * c), jnp.float32)
    ct = jnp.asarray(rng.standard_normal((n, h, wd, o)), jnp.float32)
    calls = {}
    for name, f in forms.items():
      grad = jax.grad(lambda x, w, ct, f=f: jnp.sum(f(x, w) * ct), argnums=(0, 1))
      calls[name] = ((jax.jit(f), (x, w)), (jax.jit(grad), (x, w, ct)))
    ref = [fn(*a) for fn, a in calls["xla"]]
    line = f"{(n, h, wd, c, o)}"
    for name in list(forms)[1:]:
      (y, (dx, dw)), (ry, (rdx, rdw)) = [fn(*a) for fn, a in calls[name]], ref
      errs = [float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))
              for a, b in ((y, ry), (dx, rdx), (dw, rdw))]
      line += f"  {name} error {'/'.join(f'{e:.0e}' for e in errs)}"
    times = {name: ([], []) for name in forms}
    for _ in range(5):
      for name, pair in calls.items():
        for (fn, a), out in zip(pair, times[name]):
          jax.block_until_ready(fn(*a))
          start = time.perf_counter()
          jax.block_until_ready(fn(*a))
          out.append(time.perf_counter() - start)
    base = [np.median(t) for t in times["xla"]]
    for k, label in enumerate(("forward", "fwd + bwd")):
      line += f" | {label} xla {1e3 * base[k]:.1f} ms"
      line += "".join(f", {name} {base[k] / np.median(times[name][k]):.2f} x"
                      for name in list(forms)[1:])
    print(line, flush=True)


if __name__ == "__main__":
  main()
