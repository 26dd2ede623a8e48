"""Lift-Splat: per-pixel depth distributions x context features -> sum-pooled BEV cells.

Pure jnp functions. The geometry (which BEV cell each frustum point falls in) is computed in the
graph from K and cam_to_ego, so it may differ per image, and carries no gradient; the features and
depth probabilities get exact gradients (pooling is linear in them).

Splat implementations, selected by `LSSConfig.splat`, give the same result:
- "matmul": segment_sum the depth probabilities into a per-image weight matrix
  W[cell, pixel] = sum_d p[pixel, d] [cell(pixel, d) = cell], then one batched matmul W @ context.
  Never forms the D x h x w x C lifted tensor; memory (cells + 1) x h x w per image.
- "segment_sum": lift every frustum point (D x h x w x C, the outer product) and segment_sum the
  points into cells. Simple; memory heavy.
- "scatter_add": the lifted tensor scattered with `.at[ids].add(mode="drop")`; the discarded
  segment id is out of bounds, so those updates are dropped instead of sliced off.
- "columns": when every kept point's cell depends only on (image, depth bin, image column) -- a
  level camera without skew (KITTI: ego x = z-depth, ego y = -(u - cx) d / fx, only ego z
  depends on the row) -- sum each column's rows first, one [D, h] x [h, C] matmul per column,
  then segment_sum D w column points instead of D h w. Checked in the graph
  (`row_invariant_cells`); otherwise `lax.cond` takes the "matmul" splat. Exact either way.
- "cumsum": LSS's "QuickCumsum" (src/tools.py, docs/reference.md §2.3), the PyTorch baseline: sort
  the lifted points of the whole batch by (image, cell), cumsum, keep the last point of each run
  and take differences of the kept prefix sums; backward = each point gets its cell's gradient
  (LSS's custom autograd). Float32 prefix sums over B D h w points: differences lose ~1e-6 of the
  prefix magnitude, so it agrees with the others to ~1e-5 relative, not 1e-7.
Out-of-window points go to one extra segment that is sliced off (dropped for "scatter_add").
`bevodom_jax.bench.benchmark` times them side by side (README "Benchmarks").
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp

from bevodom_jax import geometry
from bevodom_jax import lowering as lowering_lib

SPLATS = ("matmul", "segment_sum", "scatter_add", "cumsum", "columns")


DEPTH_SPACINGS = ("linear", "log")


def depth_bins(lss_cfg) -> jax.Array:
  """f32[D] z-depths, D = lss_cfg.num_depth_bins: depth_min_m + depth_step_m * arange(D)
  ("linear"), or depth_min_m * (depth_max_m / depth_min_m) ** (arange(D) / (D - 1)) ("log")."""
  num = lss_cfg.num_depth_bins
  if lss_cfg.depth_spacing not in DEPTH_SPACINGS:
    raise ValueError(f"model.lss.depth_spacing: expected one of {DEPTH_SPACINGS}, got "
                     f"{lss_cfg.depth_spacing!r}")
  if lss_cfg.depth_spacing == "log":
    if num < 2 or not 0 < lss_cfg.depth_min_m < lss_cfg.depth_max_m:
      raise ValueError(f"model.lss: log depth bins need depth_log_bins >= 2 and 0 < depth_min_m < "
                       f"depth_max_m, got {num}, {lss_cfg.depth_min_m}, {lss_cfg.depth_max_m}")
    ratio = lss_cfg.depth_max_m / lss_cfg.depth_min_m
    return lss_cfg.depth_min_m * ratio ** (jnp.arange(num, dtype=jnp.float32) / (num - 1))
  if num <= 0:
    raise ValueError(f"LSSConfig: depth_min_m={lss_cfg.depth_min_m}, depth_max_m="
                     f"{lss_cfg.depth_max_m}, depth_step_m={lss_cfg.depth_step_m} give no depth bins")
  return lss_cfg.depth_min_m + lss_cfg.depth_step_m * jnp.arange(num, dtype=jnp.float32)


def _flat_cell_ids(points, *, grid_min, cell_size, grid_shape, z_range):
  """i32[...] flat cell id ix * Y + iy of ego points f32[..., 3]; X * Y where out of grid / z range."""
  num_x, num_y = grid_shape
  ix, iy, valid = geometry.bev_cell_index(points, grid_min, cell_size, grid_shape)
  z = points[..., 2]
  valid = valid & (z >= z_range[0]) & (z < z_range[1])
  return jnp.where(valid, ix * num_y + iy, num_x * num_y)


def voxel_pool(points: jax.Array, features: jax.Array, *, grid_min: tuple[float, float],
               cell_size: float, grid_shape: tuple[int, int],
               z_range: tuple[float, float]) -> jax.Array:
  """Sums point features into BEV cells.

  Point n lands in cell (floor((x - grid_min[0]) / cell_size), floor((y - grid_min[1]) / cell_size))
  when both indices are inside grid_shape and z_range[0] <= z < z_range[1]; others are dropped.

  Args:
    points: f32[N, 3] ego points (x, y, z).
    features: f32[N, C].
  Returns:
    f32[X, Y, C], X, Y = grid_shape; empty cells are 0.
  """
  points = jnp.asarray(points, jnp.float32)
  features = jnp.asarray(features)
  if points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f"lss.voxel_pool: expected points f32[N, 3], got {points.shape}")
  if features.ndim != 2 or features.shape[0] != points.shape[0]:
    raise ValueError(f"lss.voxel_pool: expected features [N={points.shape[0]}, C], got "
                     f"{features.shape}")
  num_x, num_y = grid_shape
  ids = _flat_cell_ids(jax.lax.stop_gradient(points), grid_min=grid_min, cell_size=cell_size,
                       grid_shape=grid_shape, z_range=z_range)  # [N]
  pooled = jax.ops.segment_sum(features, ids, num_segments=num_x * num_y + 1)  # [X Y + 1, C]
  return pooled[: num_x * num_y].reshape(num_x, num_y, features.shape[1])  # [X, Y, C]


def bev_window(lss_cfg, halo: int = 0) -> tuple[int, int, int, int]:
  """(x0, y0, X_w, Y_w): the crop widened by `halo`, in cell indices of the full grid; X_w x Y_w
  is the spatial shape of `lift_splat`'s output."""
  (num_x, num_y), (crop_x, crop_y) = lss_cfg.grid_shape, lss_cfg.crop_shape
  if halo < 0:
    raise ValueError(f"lss.lift_splat: halo must be >= 0, got {halo}")
  if not (0 <= lss_cfg.crop_x0 and lss_cfg.crop_x0 + crop_x <= num_x and 0 <= lss_cfg.crop_y0
          and lss_cfg.crop_y0 + crop_y <= num_y and crop_x > 0 and crop_y > 0):
    raise ValueError(f"LSSConfig: crop x [{lss_cfg.crop_x0}, {lss_cfg.crop_x0 + crop_x}) y "
                     f"[{lss_cfg.crop_y0}, {lss_cfg.crop_y0 + crop_y}) (crop_x0, crop_y0, crop_shape)"
                     f" must lie inside grid_shape {lss_cfg.grid_shape}")
  return lss_cfg.crop_x0 - halo, lss_cfg.crop_y0 - halo, crop_x + 2 * halo, crop_y + 2 * halo


def crop_cell_centres(lss_cfg) -> tuple[jax.Array, jax.Array]:
  """Ego (x, y) in metres of the centre of every crop cell, f32[X, Y] each (X, Y = crop_shape):
  x forward from grid_min_m[0] + (crop_x0 + i + 0.5) cell_m, y left likewise."""
  cell = lss_cfg.cell_m
  num_x, num_y = lss_cfg.crop_shape
  px = lss_cfg.grid_min_m[0] + (lss_cfg.crop_x0 + jnp.arange(num_x, dtype=jnp.float32) + 0.5) * cell
  py = lss_cfg.grid_min_m[1] + (lss_cfg.crop_y0 + jnp.arange(num_y, dtype=jnp.float32) + 0.5) * cell
  return tuple(jnp.meshgrid(px, py, indexing="ij"))


def bev_cell_ids(K: jax.Array, cam_to_ego: jax.Array, *, image_hw: tuple[int, int], stride: int | tuple[int, int],
                 lss_cfg, halo: int = 0, lowering: str = "xla") -> jax.Array:
  """Cell of every frustum point in the (halo-widened) crop window.

  Args:
    K: f32[B, 3, 3] intrinsics of the network input.
    cam_to_ego: f32[B, 4, 4].
    lowering: `model.lowering` (`bevodom_jax.lowering`): "explicit" computes each feature
      cell's ego ray once and every point as t + d R ray, elementwise (the "xla" form
      transforms every frustum point by a 3-wide matmul, which XLA:CPU ran far below its GEMM
      rate); the same points up to float rounding, so a point within rounding of a cell border
      may land on the other side.
  Returns:
    i32[B, D, h, w]: ix_w * Y_w + iy_w for window cell (ix_w, iy_w) = full-grid cell minus
    (crop_x0 - halo, crop_y0 - halo); X_w * Y_w (the discarded segment) for points outside the full
    grid, outside the window or outside z_range_m.
  """
  x0, y0, win_x, win_y = bev_window(lss_cfg, halo)
  K = jax.lax.stop_gradient(jnp.asarray(K, jnp.float32))
  cam_to_ego = jax.lax.stop_gradient(jnp.asarray(cam_to_ego, jnp.float32))
  if K.ndim != 3 or K.shape[1:] != (3, 3) or cam_to_ego.shape != (K.shape[0], 4, 4):
    raise ValueError(f"lss.bev_cell_ids: expected K f32[B, 3, 3] and cam_to_ego f32[B, 4, 4], got "
                     f"{K.shape} and {cam_to_ego.shape}")
  if lowering_lib.resolve(lowering) == "explicit":
    unit = geometry.frustum(image_hw, stride, jnp.ones((1,), jnp.float32))[0]  # [h, w, 3], d = 1
    ray_cam = geometry.unproject(unit, K)  # [B, h, w, 3] camera point at z-depth 1
    rot, trans = cam_to_ego[:, None, None, :3, :3], cam_to_ego[:, None, None, None, :3, 3]
    ray = (rot[..., 0] * ray_cam[..., 0:1] + rot[..., 1] * ray_cam[..., 1:2]
           + rot[..., 2] * ray_cam[..., 2:3])  # [B, h, w, 3] = R ray_cam, in ego axes
    points = trans + depth_bins(lss_cfg)[None, :, None, None, None] * ray[:, None]  # [B,D,h,w,3]
  else:
    rays = geometry.frustum(image_hw, stride, depth_bins(lss_cfg))  # [D, h, w, 3]
    points = geometry.frustum_points_ego(rays, K, cam_to_ego)  # [B, D, h, w, 3]
  ix, iy, in_grid = geometry.bev_cell_index(points, lss_cfg.grid_min_m, lss_cfg.cell_m,
                                            lss_cfg.grid_shape)
  local_x, local_y = ix - x0, iy - y0
  z = points[..., 2]
  keep = (in_grid & (local_x >= 0) & (local_x < win_x) & (local_y >= 0) & (local_y < win_y)
          & (z >= lss_cfg.z_range_m[0]) & (z < lss_cfg.z_range_m[1]))
  return jnp.where(keep, local_x * win_y + local_y, win_x * win_y)  # [B, D, h, w]


DEPTH_PRIORS = ("none", "ground")


def ground_depth_prior(K: jax.Array, cam_to_ego: jax.Array, *, image_hw: tuple[int, int],
                       stride: int | tuple[int, int], lss_cfg) -> jax.Array | None:
  """Log-prior over the depth bins from the ground plane (`lss_cfg.depth_prior`), or None.

  "ground": feature cell (i, j) whose centre ray meets the plane z_ego = ground_z_m at a z-depth
  g inside [depth_min_m, depth_max_m] gets -0.5 ((bin_d - g) / depth_prior_sigma_m)^2; every other
  cell (sky, above the horizon, ground beyond the range) gets 0 (flat). A flat road seen by a
  camera of known height: inverse perspective mapping, used only as a starting point.

  Returns:
    f32[B, h, w, D] (constant w.r.t. the parameters) or None for "none".
  """
  if lss_cfg.depth_prior not in DEPTH_PRIORS:
    raise ValueError(f"LSSConfig.depth_prior: expected one of {DEPTH_PRIORS}, got "
                     f"{lss_cfg.depth_prior!r}")
  if lss_cfg.depth_prior == "none":
    return None
  if lss_cfg.depth_prior_sigma_m <= 0:
    raise ValueError(f"LSSConfig.depth_prior_sigma_m: expected > 0, got "
                     f"{lss_cfg.depth_prior_sigma_m}")
  K = jax.lax.stop_gradient(jnp.asarray(K, jnp.float32))
  cam_to_ego = jax.lax.stop_gradient(jnp.asarray(cam_to_ego, jnp.float32))
  bins = depth_bins(lss_cfg)  # [D]
  unit = geometry.frustum(image_hw, stride, jnp.ones((1,), jnp.float32))[0]  # [h, w, 3], depth 1
  ray = geometry.unproject(unit, K)  # [B, h, w, 3] camera point at z-depth 1
  down = jnp.einsum("bj,bhwj->bhw", cam_to_ego[:, 2, :3], ray)  # ego z gained per metre of depth
  height = lss_cfg.ground_z_m - cam_to_ego[:, 2, 3][:, None, None]  # [B, 1, 1], < 0 for a road
  ground = height / jnp.where(down < 0, down, -1.0)  # z-depth where the ray meets the road
  hit = (down < 0) & (ground >= lss_cfg.depth_min_m) & (ground <= lss_cfg.depth_max_m)
  logp = -0.5 * jnp.square((bins - ground[..., None]) / lss_cfg.depth_prior_sigma_m)
  return jnp.where(hit[..., None], logp, 0.0)  # [B, h, w, D]


def depth_distribution(depth_logits: jax.Array, K: jax.Array, cam_to_ego: jax.Array, *,
                       image_hw: tuple[int, int], stride: int | tuple[int, int], lss_cfg) -> jax.Array:
  """f32[B, h, w, D] softmax over the depth bins of the logits plus `ground_depth_prior`."""
  depth_logits = depth_logits.astype(jnp.float32)
  prior = ground_depth_prior(K, cam_to_ego, image_hw=image_hw, stride=stride, lss_cfg=lss_cfg)
  if prior is not None:
    depth_logits = depth_logits + prior
  return jax.nn.softmax(depth_logits, axis=-1)


def lift(depth_probs: jax.Array, context: jax.Array) -> jax.Array:
  """Outer product f32[B, D, h, w, C] = depth_probs[b, h, w, d] * context[b, h, w, c]."""
  return jnp.einsum("bhwd,bhwc->bdhwc", depth_probs, context)  # [B, D, h, w, C]


@jax.custom_vjp
def _quick_cumsum(x: jax.Array, ranks: jax.Array) -> tuple[jax.Array, jax.Array]:
  """LSS `QuickCumsum` on points sorted by rank: f32[N, C], i32[N] -> (run sums f32[N, C], kept).

  Row i of the sums holds the sum of rank[i]'s run when i is the last point of its run
  (kept[i]), else garbage that the caller drops.
  """
  sums, kept, _ = _quick_cumsum_fwd_impl(x, ranks)
  return sums, kept


def _quick_cumsum_fwd_impl(x, ranks):
  num_points = x.shape[0]
  prefix = jnp.cumsum(x, axis=0)  # [N, C]
  kept = jnp.concatenate([ranks[1:] != ranks[:-1], jnp.ones((1,), bool)])  # last of each run
  # Index of the previous run's last point (-1 before the first run), by a running max.
  positions = jnp.arange(num_points)
  last_before = jax.lax.cummax(jnp.where(kept, positions, -1), axis=0)  # [N]
  previous_end = jnp.concatenate([jnp.full((1,), -1, last_before.dtype), last_before[:-1]])
  before = jnp.where((previous_end >= 0)[:, None], prefix[jnp.maximum(previous_end, 0)], 0.0)
  # `back[i]` = index of the last point of i's run: where its gradient comes from.
  back = jnp.flip(jax.lax.cummin(jnp.flip(jnp.where(kept, positions, num_points)), axis=0))
  return prefix - before, kept, back


def _quick_cumsum_fwd(x, ranks):
  sums, kept, back = _quick_cumsum_fwd_impl(x, ranks)
  return (sums, kept), back


def _quick_cumsum_bwd(back, grads):
  grad_sums, _ = grads
  return grad_sums[back], None  # LSS: gradx[back]; ranks get no gradient


_quick_cumsum.defvjp(_quick_cumsum_fwd, _quick_cumsum_bwd)


def _splat_cumsum(lifted: jax.Array, ids: jax.Array, num_cells: int) -> jax.Array:
  """QuickCumsum pooling: lifted f32[B, N, C], ids i32[B, N] in [0, cells] -> f32[B, cells, C]."""
  batch, num_points, channels = lifted.shape
  ranks = (ids + (num_cells + 1) * jnp.arange(batch)[:, None]).reshape(-1)  # [B N] batch-major
  order = jnp.argsort(ranks, stable=True)
  ranks = ranks[order]
  sums, kept = _quick_cumsum(lifted.reshape(-1, channels)[order], ranks)  # [B N, C]
  # Kept rows are unique (image, cell) pairs; the rest get distinct out-of-bounds targets (dropped).
  out_of_bounds = batch * (num_cells + 1) + jnp.arange(ranks.shape[0])
  target = jnp.where(kept, ranks, out_of_bounds)
  bev = jnp.zeros((batch * (num_cells + 1), channels), lifted.dtype)
  bev = bev.at[target].set(sums, mode="drop", unique_indices=True)
  return bev.reshape(batch, num_cells + 1, channels)[:, :num_cells]  # [B, cells, C]


def _splat_matmul(depth_probs: jax.Array, context: jax.Array, ids: jax.Array,
                  num_cells: int) -> jax.Array:
  """The "matmul" splat: f32[B, h, w, D], f32[B, h, w, C], i32[B, D, h, w] -> f32[B, cells, C]."""
  batch, h, w, num_depths = depth_probs.shape
  num_pixels = h * w
  probs = jnp.moveaxis(depth_probs, -1, 1).reshape(batch, num_depths, num_pixels)  # [B, D, hw]
  # Segment (cell, pixel) of the weight matrix, flattened.
  segments = ids.reshape(batch, num_depths, num_pixels) * num_pixels + jnp.arange(num_pixels)

  def weights_of(p, s):  # [D, hw], [D, hw] -> [cells + 1, hw]
    flat = jax.ops.segment_sum(p.reshape(-1), s.reshape(-1),
                               num_segments=(num_cells + 1) * num_pixels)
    return flat.reshape(num_cells + 1, num_pixels)

  weights = jax.vmap(weights_of)(probs, segments)  # [B, cells + 1, hw]
  ctx = context.reshape(batch, num_pixels, context.shape[-1])  # [B, hw, C]
  return jnp.einsum("bnp,bpc->bnc", weights, ctx)[:, :num_cells]  # [B, cells, C]


def row_invariant_cells(ids: jax.Array, num_cells: int) -> tuple[jax.Array, jax.Array]:
  """Whether each kept point's cell depends only on (image, depth bin, column).

  Args:
    ids: i32[B, D, h, w] from `bev_cell_ids`; `num_cells` (X_w Y_w) marks a discarded point.
  Returns:
    (bool[]: every point is discarded or in its column's cell, i32[B, D, w] the column's cell,
    num_cells where no row of the column is kept).
  """
  column = jnp.max(jnp.where(ids != num_cells, ids, -1), axis=2)  # [B, D, w]
  invariant = jnp.all((ids == num_cells) | (ids == column[:, :, None, :]))
  return invariant, jnp.where(column >= 0, column, num_cells)


def _splat_by_columns(depth_probs: jax.Array, context: jax.Array, ids: jax.Array,
                      column_ids: jax.Array, num_cells: int) -> jax.Array:
  """The fast branch of "columns"; exact only when `row_invariant_cells(ids)` holds."""
  batch, _, w, num_depths = depth_probs.shape
  channels = context.shape[-1]
  weights = jnp.moveaxis(depth_probs, -1, 1) * (ids != num_cells)  # [B, D, h, w], 0 if dropped
  columns = jnp.einsum("bdhw,bhwc->bwdc", weights, context)  # [B, w, D, C], rows summed
  targets = jnp.moveaxis(column_ids, 1, 2).reshape(batch, w * num_depths)  # [B, w D]
  pool = lambda f, s: jax.ops.segment_sum(f, s, num_segments=num_cells + 1)
  return jax.vmap(pool)(columns.reshape(batch, w * num_depths, channels),
                        targets)[:, :num_cells]  # [B, cells, C]


_COLUMNS_FAST_BRANCH_ONLY = False  # set by `columns_fast_branch_only`


@contextlib.contextmanager
def columns_fast_branch_only():
  """While active, the "columns" splat is traced as its fast branch alone (no `lax.cond`; exact
  only where `row_invariant_cells` holds). For FLOP counts of the branch that runs:
  `cost_analysis()` adds up both branches of a cond. JAX's caches are cleared on entry and exit,
  so no trace made inside is reused outside, or the other way round."""
  global _COLUMNS_FAST_BRANCH_ONLY
  jax.clear_caches()
  _COLUMNS_FAST_BRANCH_ONLY = True
  try:
    yield
  finally:
    _COLUMNS_FAST_BRANCH_ONLY = False
    jax.clear_caches()


def _splat_columns(depth_probs: jax.Array, context: jax.Array, ids: jax.Array,
                   num_cells: int) -> jax.Array:
  """The "columns" splat (module docstring), "matmul" when the cells depend on the row."""
  invariant, column_ids = row_invariant_cells(ids, num_cells)
  by_columns = lambda p, c, i, col: _splat_by_columns(p, c, i, col, num_cells)
  if _COLUMNS_FAST_BRANCH_ONLY:
    return by_columns(depth_probs, context, ids, column_ids)
  # Rematerialised: the branch not taken still adds its residuals (zeros) to the backward pass;
  # the matmul splat's [B, cells + 1, h w] weights would cost 155 MB at the paper shape.
  general = jax.checkpoint(lambda p, c, i, _: _splat_matmul(p, c, i, num_cells))
  return jax.lax.cond(invariant, by_columns, general, depth_probs, context, ids, column_ids)


def lift_splat(depth_probs: jax.Array, context: jax.Array, K: jax.Array, cam_to_ego: jax.Array, *,
               image_hw: tuple[int, int], stride: int | tuple[int, int], lss_cfg, halo: int = 0,
               lowering: str = "xla") -> jax.Array:
  """BEV of the crop: sum over frustum points in a cell of depth_probs[d] * context.

  Args:
    depth_probs: f32[B, h, w, D], h, w = ceil(image_hw / stride), D = lss_cfg.num_depth_bins.
    context: f32[B, h, w, C].
    K: f32[B, 3, 3]; cam_to_ego: f32[B, 4, 4].
    lowering: `model.lowering` (`bevodom_jax.lowering`), for `bev_cell_ids`.
    image_hw, stride, lss_cfg, halo: static. The output covers full-grid cells
      [crop_x0 - halo, crop_x0 + X_c + halo) x [crop_y0 - halo, crop_y0 + Y_c + halo); window cells
      outside the full grid stay 0.
  Returns:
    f32[B, X_c + 2 halo, Y_c + 2 halo, C] (x forward index, y left index).
  """
  if lss_cfg.splat not in SPLATS:
    raise ValueError(f"LSSConfig.splat: expected one of {SPLATS}, got {lss_cfg.splat!r}")
  depth_probs = jnp.asarray(depth_probs, jnp.float32)
  context = jnp.asarray(context, jnp.float32)
  h, w = geometry.feature_hw(image_hw, stride)
  num_depths = lss_cfg.num_depth_bins
  if depth_probs.ndim != 4 or depth_probs.shape[1:] != (h, w, num_depths):
    raise ValueError(f"lss.lift_splat: expected depth_probs f32[B, {h}, {w}, {num_depths}] (image "
                     f"{image_hw} / stride {stride}, lss.num_depth_bins), got {depth_probs.shape}")
  batch = depth_probs.shape[0]
  if context.ndim != 4 or context.shape[:3] != (batch, h, w):
    raise ValueError(f"lss.lift_splat: expected context f32[{batch}, {h}, {w}, C], got "
                     f"{context.shape}")
  channels = context.shape[-1]
  _, _, win_x, win_y = bev_window(lss_cfg, halo)
  num_cells = win_x * win_y
  ids = bev_cell_ids(K, cam_to_ego, image_hw=image_hw, stride=stride, lss_cfg=lss_cfg,
                     halo=halo, lowering=lowering)  # [B, D, h, w]

  if lss_cfg.splat == "matmul":
    bev = _splat_matmul(depth_probs, context, ids, num_cells)  # [B, cells, C]
  elif lss_cfg.splat == "columns":
    bev = _splat_columns(depth_probs, context, ids, num_cells)  # [B, cells, C]
  elif lss_cfg.splat == "segment_sum":
    lifted = lift(depth_probs, context).reshape(batch, -1, channels)  # [B, D h w, C]
    pool = lambda f, s: jax.ops.segment_sum(f, s, num_segments=num_cells + 1)
    bev = jax.vmap(pool)(lifted, ids.reshape(batch, -1))[:, :num_cells]  # [B, cells, C]
  elif lss_cfg.splat == "scatter_add":
    lifted = lift(depth_probs, context).reshape(batch, -1, channels)  # [B, D h w, C]
    # Id `num_cells` (the discarded segment) is out of bounds: mode="drop" skips it.
    pool = lambda f, s: jnp.zeros((num_cells, channels), f.dtype).at[s].add(f, mode="drop")
    bev = jax.vmap(pool)(lifted, ids.reshape(batch, -1))  # [B, cells, C]
  else:  # "cumsum"
    lifted = lift(depth_probs, context).reshape(batch, -1, channels)  # [B, D h w, C]
    bev = _splat_cumsum(lifted, ids.reshape(batch, -1), num_cells)  # [B, cells, C]
  return bev.reshape(batch, win_x, win_y, channels)  # [B, X_w, Y_w, C]
