"""Local correlation of two BEV maps over the (2r + 1)^2 displacement window.

    corr[b, x, y, (dx + r) (2r + 1) + (dy + r)] = sum_c f1[b, x, y, c] f2[b, x + dx, y + dy, c]

with f1 = frame t, f2 = frame t+1, zero where (x + dx, y + dy) leaves the map (the authors'
`SpatialCorrelationSampler`, REFERENCE.md §4); unnormalised (the model may divide by C).

Sign (ego x forward): when the car moves forward by k cells, static content appears k cells nearer
in frame t+1, f2[x - k] = f1[x], so the peak is at dx = -k (DESIGN.md, correlation).

Two implementations, `impl=`:
- "slice" (default): pad f2 by r and take (2r + 1)^2 static slices. Static indices only.
- "roll": `jax.vmap` over the displacement set of a dynamic `jnp.roll`, masked with `jnp.where`.
  On jax 0.10.2 CPU the masked-multiply variant of this form (`sum(f1 * roll(f2)) * mask`) is
  miscompiled by XLA's YNNPACK fusion at realistic shapes (B >= 2, maps >= 64 x 64): wrong shifts
  are mixed in. The `jnp.where` form here is correct in the tests, but the form is fragile and
  slower on CPU, so it is not the default (tests/test_correlation.py keeps a regression test).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

IMPLS = ("slice", "roll")
DEFAULT_IMPL = "slice"


def displacements(max_shift: int) -> list[tuple[int, int]]:
  """The (dx, dy) of each output channel, channel k = (dx + r) (2r + 1) + (dy + r)."""
  r = max_shift
  return [(dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1)]


def _check(name: str, f1, f2, max_shift: int, impl: str) -> None:
  if f1.ndim != 4 or f1.shape != f2.shape:
    raise ValueError(f"correlation.{name}: expected f1, f2 of equal shape [B, X, Y, C], got "
                     f"{f1.shape} and {f2.shape}")
  if not isinstance(max_shift, int) or max_shift < 0:
    raise ValueError(f"correlation.{name}: max_shift must be an int >= 0, got {max_shift!r}")
  if impl not in IMPLS:
    raise ValueError(f"correlation.{name}: impl must be one of {IMPLS}, got {impl!r}")


def _correlation_slice(f1: jax.Array, f2: jax.Array, r: int) -> jax.Array:
  _, num_x, num_y, _ = f1.shape
  f2_padded = jnp.pad(f2, ((0, 0), (r, r), (r, r), (0, 0)))  # [B, X + 2r, Y + 2r, C]
  planes = [jnp.sum(f1 * f2_padded[:, r + dx: r + dx + num_x, r + dy: r + dy + num_y], axis=-1)
            for dx, dy in displacements(r)]  # K x [B, X, Y]
  return jnp.stack(planes, axis=-1)  # [B, X, Y, K]


def _correlation_roll(f1: jax.Array, f2: jax.Array, r: int) -> jax.Array:
  _, num_x, num_y, _ = f1.shape
  shifts = jnp.asarray(displacements(r), jnp.int32)  # [K, 2]
  xs, ys = jnp.arange(num_x), jnp.arange(num_y)

  def one(shift):  # [2] -> [B, X, Y]
    dx, dy = shift[0], shift[1]
    # f2_shifted[:, x, y] = f2[:, (x + dx) mod X, (y + dy) mod Y]; the wrapped part is masked.
    f2_shifted = jnp.roll(f2, (-dx, -dy), axis=(1, 2))
    inside = (((xs + dx >= 0) & (xs + dx < num_x))[:, None]
              & ((ys + dy >= 0) & (ys + dy < num_y))[None, :])  # [X, Y]
    # jnp.where, not "* inside": the multiply form is miscompiled on XLA CPU (module docstring).
    return jnp.where(inside, jnp.sum(f1 * f2_shifted, axis=-1), 0.0)

  return jnp.moveaxis(jax.vmap(one)(shifts), 0, -1)  # [K, B, X, Y] -> [B, X, Y, K]


def local_correlation(f1: jax.Array, f2: jax.Array, max_shift: int, *,
                      impl: str = DEFAULT_IMPL) -> jax.Array:
  """Zero-padded local correlation.

  Args:
    f1, f2: f32[B, X, Y, C] BEV maps of frames t and t+1.
    max_shift: r (static); any r >= 0, also r >= X or Y (those channels are 0).
    impl: "slice" or "roll" (same result).
  Returns:
    f32[B, X, Y, (2r + 1)^2], channel (dx + r) (2r + 1) + (dy + r).
  """
  _check("local_correlation", f1, f2, max_shift, impl)
  if impl == "slice":
    return _correlation_slice(f1, f2, max_shift)
  return _correlation_roll(f1, f2, max_shift)


def halo_correlation(f1: jax.Array, f2: jax.Array, max_shift: int, *,
                     impl: str = DEFAULT_IMPL) -> jax.Array:
  """Correlation of the centre of maps that carry an r-cell halo on every side.

  Shifted indices may use the halo, so the centre has no zero-padding artefacts (BEV-ODOM2 style).

  Args:
    f1, f2: f32[B, X + 2r, Y + 2r, C] (e.g. `lss.lift_splat(..., halo=r)`).
    max_shift: r (static).
  Returns:
    f32[B, X, Y, (2r + 1)^2]: corr[b, x, y, k] = sum_c f1[b, x + r, y + r, c]
    f2[b, x + r + dx, y + r + dy, c].
  """
  _check("halo_correlation", f1, f2, max_shift, impl)
  r = max_shift
  _, num_xh, num_yh, _ = f1.shape
  num_x, num_y = num_xh - 2 * r, num_yh - 2 * r
  if num_x <= 0 or num_y <= 0:
    raise ValueError(f"correlation.halo_correlation: maps {f1.shape} are too small for a "
                     f"{r}-cell halo on each side")
  if impl == "roll":
    return _correlation_roll(f1, f2, r)[:, r: r + num_x, r: r + num_y]  # [B, X, Y, K]
  centre = f1[:, r: r + num_x, r: r + num_y]  # [B, X, Y, C]
  planes = [jnp.sum(centre * f2[:, r + dx: r + dx + num_x, r + dy: r + dy + num_y], axis=-1)
            for dx, dy in displacements(r)]  # K x [B, X, Y]
  return jnp.stack(planes, axis=-1)  # [B, X, Y, K]
