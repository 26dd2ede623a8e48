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
      mean: ~4 %).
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


def conv_replicate_padded(lhs, rhs, window_strides, padding, lhs_dilation=None,
                          rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                          precision=None, **unused):
  """A 3x3 stride-1 NHWC / HWIO conv of `lhs` replicate-padded by one pixel (give it to
  `flax.linen.Conv` with padding ((1, 1), (1, 1))), as XLA's conv with that padding as zeros
  plus the conv of the difference, which lives on the border ring: four strips of three rows or
  columns, one output row or column each. Linear in `lhs`, so the same result."""
  conv = functools.partial(jax.lax.conv_general_dilated, window_strides=(1, 1),
                           dimension_numbers=dimension_numbers, precision=precision)
  height, width = lhs.shape[1:3]
  if (rhs.shape[:2] != (3, 3) or tuple(window_strides) != (1, 1) or feature_group_count != 1
      or any(d not in (None, 1) for d in (*(lhs_dilation or ()), *(rhs_dilation or ())))
      or [tuple(p) for p in padding] != [(1, 1), (1, 1)] or min(height, width) < 3):
    raise ValueError(f"conv_replicate_padded: needs a 3x3 stride-1 conv with padding 1 of a map "
                     f"of at least 3 x 3, got kernel {rhs.shape}, strides {window_strides}, "
                     f"padding {padding}, input {lhs.shape}")
  out = conv(lhs, rhs, padding=((1, 1), (1, 1)))
  top = conv(_ring(lhs[:, :2])[:, :3], rhs, padding="VALID")  # output row 0
  bottom = conv(_ring(lhs[:, -2:])[:, -3:], rhs, padding="VALID")  # row H - 1
  left = conv(_ring(lhs[:, :, :2])[:, :, :3], rhs, padding="VALID")[:, 1:-1]  # col 0, rows 1..
  right = conv(_ring(lhs[:, :, -2:])[:, :, -3:], rhs, padding="VALID")[:, 1:-1]
  out = out.at[:, :1].add(top).at[:, -1:].add(bottom)
  return out.at[:, 1:-1, :1].add(left).at[:, 1:-1, -1:].add(right)
