"""How a few of the model's ops are lowered (`model.lowering`); every form computes the same
function (up to float rounding), only the XLA program differs.

- "xla": the plain ops (`lax.conv_general_dilated` for every conv, `jnp.pad(mode="edge")`,
  the frustum points by a matmul, the image high-pass as two dense blurs then cell means): the
  forms the model had first, kept as the baseline that `experiments.benchmark` measures the
  others against in the same run.
- "explicit": forms written for XLA:CPU, from a per-thunk trace of the train step (the shares
  below are of that trace, taken while another job shared the machine; on a quiet machine the
  whole step gained 1.25 x timed in alternation with "xla" under glibc's default malloc, and
  1.05 x under the tunables the commands now run with (`bevodom_jax/allocator.py`; README
  "Benchmarks"): what these forms saved was mostly the cost of fresh buffers):
    * 1x1 convs as one GEMM (XLA's kernel-gradient conv of the 64 -> 320 head: ~3 %);
    * replicate padding with a hand-written backward (the transpose of the edge pad was a chain
      of full-size pads and adds: ~8 %), and for stride-1 3x3 convs no padded copy at all: the
      conv with zero padding plus the border ring's correction (XLA:CPU's conv with the padding
      inside is 2-3x faster than a VALID conv over the padded map: 57 vs 132 ms forward +
      backward for the decoder's first conv, quiet machine);
    * the frustum points of `lss.bev_cell_ids` as t + d R ray, elementwise (a 3-wide matmul
      over every point: ~6 %);
    * the compact encoder's high-pass cell means as GEMMs with the cell average folded into the
      blur matrices (`compact.highpass_cell_means`; the 320 x 320 column blur and the patch
      mean: ~4 %);
    * (2026-12-24, under the tunables) the replicate-padded 3x3 conv's backward written by hand
      (that of the edge pad + VALID conv) and GroupNorm's statistics as per-channel sums first
      (`group_norm`): the train step 1.07 x and 1.09 x together, timed in alternation.
- "auto" (default): `FASTEST_LOWERING` of the backend (measured with `python -m
  experiments.benchmark`, README "Benchmarks"), else "xla".
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

LOWERINGS = ("auto", "xla", "explicit")
FASTEST_LOWERING = {"cpu": "explicit"}


def resolve(lowering: str, backend: str | None = None) -> str:
  """"auto" -> the backend's fastest form; "xla" / "explicit" unchanged."""
  if lowering not in LOWERINGS:
    raise ValueError(f"model.lowering: expected one of {LOWERINGS}, got {lowering!r}")
  if lowering != "auto":
    return lowering
  return FASTEST_LOWERING.get(backend or jax.default_backend(), "xla")


# ---------------------------------------------------------------------------------------------
# 1x1 convolutions.


def _conv_1x1(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
              dimension_numbers=None, feature_group_count=1, precision=None, **unused):
  """`lax.conv_general_dilated` for an NHWC / HWIO 1x1 kernel without padding or dilation as
  one GEMM over the (strided) pixels; anything else goes to `lax.conv_general_dilated`."""
  plain = (rhs.shape[:2] == (1, 1) and feature_group_count == 1 and lhs.ndim == 4
           and all(d in (None, 1) for d in (*(lhs_dilation or ()), *(rhs_dilation or ())))
           and (padding == "VALID" or padding == "SAME"
                or all(tuple(p) == (0, 0) for p in padding)))
  if not plain:
    return jax.lax.conv_general_dilated(
        lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
        dimension_numbers=dimension_numbers, feature_group_count=feature_group_count,
        precision=precision)
  sr, sc = window_strides
  x = lhs[:, ::sr, ::sc, :] if (sr, sc) != (1, 1) else lhs
  batch, h, w, cin = x.shape
  out = jnp.dot(x.reshape(batch * h * w, cin), rhs.reshape(cin, rhs.shape[-1]),
                precision=precision)
  return out.reshape(batch, h, w, rhs.shape[-1])


def conv_general_dilated(lowering: str):
  """The `conv_general_dilated` to give `flax.linen.Conv` (None: flax's default)."""
  return _conv_1x1 if resolve(lowering) == "explicit" else None


# ---------------------------------------------------------------------------------------------
# Replicate padding.


@jax.custom_vjp
def _edge_pad_1(x: jax.Array) -> jax.Array:
  return jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")


def _edge_pad_1_fwd(x):
  return _edge_pad_1(x), None


def _edge_pad_1_bwd(_, g):
  # Each border row / column of the padded map is a copy of the edge row / column next to it:
  # its gradient adds onto that edge (corners reach the corner pixel through both steps).
  rows = g[:, 1:-1]
  rows = rows.at[:, 0].add(g[:, 0]).at[:, -1].add(g[:, -1])  # [B, H, W + 2, C]
  cols = rows[:, :, 1:-1]
  return (cols.at[:, :, 0].add(rows[:, :, 0]).at[:, :, -1].add(rows[:, :, -1]),)


_edge_pad_1.defvjp(_edge_pad_1_fwd, _edge_pad_1_bwd)


def edge_pad_1(x: jax.Array, lowering: str) -> jax.Array:
  """`x [B, H, W, C]` padded by one replicated pixel on each side of H and W."""
  if x.ndim != 4 or min(x.shape[1:3]) < 1:
    raise ValueError(f"edge_pad_1: expected [B, H, W, C] with H, W >= 1, got {x.shape}")
  if resolve(lowering) == "explicit":
    return _edge_pad_1(x)
  return jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")


def _ring(strip: jax.Array) -> jax.Array:
  """Replicate minus zero padding (by one pixel) of a strip: non-zero only on its border."""
  pad = ((0, 0), (1, 1), (1, 1), (0, 0))
  return jnp.pad(strip, pad, mode="edge") - jnp.pad(strip, pad)


def _conv_3x3(lhs, rhs, padding, dimension_numbers, precision):
  return jax.lax.conv_general_dilated(lhs, rhs, (1, 1), padding,
                                      dimension_numbers=dimension_numbers, precision=precision)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv_replicate_3x3(lhs, rhs, dimension_numbers, precision):
  conv = functools.partial(_conv_3x3, dimension_numbers=dimension_numbers, precision=precision)
  out = conv(lhs, rhs, ((1, 1), (1, 1)))
  top = conv(_ring(lhs[:, :2])[:, :3], rhs, "VALID")  # output row 0
  bottom = conv(_ring(lhs[:, -2:])[:, -3:], rhs, "VALID")  # row H - 1
  left = conv(_ring(lhs[:, :, :2])[:, :, :3], rhs, "VALID")[:, 1:-1]  # col 0, rows 1..
  right = conv(_ring(lhs[:, :, -2:])[:, :, -3:], rhs, "VALID")[:, 1:-1]
  out = out.at[:, :1].add(top).at[:, -1:].add(bottom)
  return out.at[:, 1:-1, :1].add(left).at[:, 1:-1, -1:].add(right)


def _conv_replicate_3x3_fwd(lhs, rhs, dimension_numbers, precision):
  return _conv_replicate_3x3(lhs, rhs, dimension_numbers, precision), (lhs, rhs)


def _conv_replicate_3x3_bwd(dimension_numbers, precision, residuals, g):
  # The backward of the plain form (VALID conv over the edge-padded map, then the edge pad's
  # transpose): one input-gradient and one kernel-gradient conv. The autodiff of the forward's
  # ring correction instead padded each strip's gradient to full size, and XLA:CPU fused that
  # chain into a slow full-size loop (a per-thunk trace of the `cpu` step; DESIGN.md).
  lhs, rhs = residuals
  padded = jnp.pad(lhs, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
  _, vjp = jax.vjp(lambda p, w: _conv_3x3(p, w, "VALID", dimension_numbers, precision),
                   padded, rhs)
  d_padded, d_rhs = vjp(g)
  return _edge_pad_1_bwd(None, d_padded)[0], d_rhs


_conv_replicate_3x3.defvjp(_conv_replicate_3x3_fwd, _conv_replicate_3x3_bwd)


def conv_replicate_padded(lhs, rhs, window_strides, padding, lhs_dilation=None,
                          rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                          precision=None, **unused):
  """A 3x3 stride-1 NHWC / HWIO conv of `lhs` replicate-padded by one pixel (give it to
  `flax.linen.Conv` with padding ((1, 1), (1, 1))). Forward: XLA's conv with that padding as
  zeros plus the conv of the difference, which lives on the border ring: four strips of three
  rows or columns, one output row or column each (linear in `lhs`, so the same result).
  Backward: that of the edge pad + VALID conv (a custom VJP)."""
  height, width = lhs.shape[1:3]
  if (rhs.shape[:2] != (3, 3) or tuple(window_strides) != (1, 1) or feature_group_count != 1
      or any(d not in (None, 1) for d in (*(lhs_dilation or ()), *(rhs_dilation or ())))
      or [tuple(p) for p in padding] != [(1, 1), (1, 1)] or min(height, width) < 3):
    raise ValueError(f"conv_replicate_padded: needs a 3x3 stride-1 conv with padding 1 of a map "
                     f"of at least 3 x 3, got kernel {rhs.shape}, strides {window_strides}, "
                     f"padding {padding}, input {lhs.shape}")
  return _conv_replicate_3x3(lhs, rhs, dimension_numbers, precision)


# ---------------------------------------------------------------------------------------------
# GroupNorm.


def group_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, groups: int,
               epsilon: float) -> jax.Array:
  """GroupNorm of `x [N, ..., C]` over every axis but N within each of `groups` channel groups
  (flax's `nn.GroupNorm`: mean and E[x^2] - mean^2 in float32, then the per-channel scale and
  bias), written as per-channel sums over the pixels first and the group sums of those [N, C]
  second. flax reduces the [N, H, W, G, C / G] view over three strided axes in one go, which
  XLA:CPU ran ~2x slower forward + backward (GroupNorm alone at the `cpu` step's shapes, XLA's
  default flags)."""
  batch, channels = x.shape[0], x.shape[-1]
  if channels % groups:
    raise ValueError(f"group_norm: {channels} channels do not split into {groups} groups")
  flat = x.reshape(batch, -1, channels).astype(jnp.float32)  # [N, P, C]
  count = flat.shape[1] * (channels // groups)
  sums = jnp.sum(flat, axis=1).reshape(batch, groups, -1).sum(-1)  # [N, G]
  squares = jnp.sum(flat * flat, axis=1).reshape(batch, groups, -1).sum(-1)
  mean = sums / count
  var = jnp.maximum(squares / count - mean * mean, 0.0)
  inv = jnp.repeat(jax.lax.rsqrt(var + epsilon), channels // groups, axis=1)  # [N, C]
  mul = inv * scale.astype(jnp.float32)
  add = bias.astype(jnp.float32) - jnp.repeat(mean, channels // groups, axis=1) * mul
  out = flat * mul[:, None] + add[:, None]
  return out.reshape(x.shape).astype(x.dtype)
