"""The renderer: one camera pose -> an RGB image of the world, vectorised per pixel.

Ray-plane for the ground (to 600 m), ray-box slabs for the boxes within the cull radius that
project into the view (each on its clipped screen rectangle, front to back, skipped when already
hidden), a z-buffer; every ground or box pixel gets a palette index and a scalar (texture x
Lambert shading x fog transmittance), composed once per colour plane, with a sky of clouds on
top. The ground colour comes from the three tiles of `data_prep.world.textures`, sampled at a mip
level chosen from the pixel footprint; lane markings, sidewalks and yards from the road offsets.
`Renderer.finish` adds optics blur, exposure gain, vignetting and sensor noise.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from data_prep.world.camera import IMAGE_SIZE
from data_prep.world.city import (BUILDING, CANOPY, CAR, FLAT, LANE_EDGE_M, ROAD_HALF_M,
                                  SIDEWALK_M, Boxes, World)
from data_prep.world.style import Style

NEAR_M = 0.1
GROUND_FAR_M = 600.0
CULL_BUILDING_M = 130.0
CULL_SMALL_M = 70.0
FOG_M = 450.0  # fog transmittance exp(-range / FOG_M)

# Palette indices of the ground materials (asphalt, sidewalk, kerb, markings, 8 yard shades from
# grass to dirt), then of the parts that replace a box's own colour (glass, sills, car glass,
# wheels), then of the boxes' own colours.
_YARD_SHADES = 8
ASPHALT, SIDEWALK, KERB, MARKING, CENTRE_MARKING, YARD = range(6)
GLASS, SILL, CAR_GLASS, WHEEL = range(YARD + _YARD_SHADES, YARD + _YARD_SHADES + 4)
_BOX_COLOR0 = WHEEL + 1  # palette index of box 0's own colour


def _palette(style: Style) -> np.ndarray:
  """f32[_BOX_COLOR0, 3] the palette entries before the boxes' own colours."""
  shade = (np.arange(_YARD_SHADES, dtype=np.float32) / (_YARD_SHADES - 1))[:, None]
  grass = np.array(style.grass, np.float32)
  return np.concatenate([
      np.array([style.asphalt, style.sidewalk, style.kerb, style.marking, style.centre_marking],
               np.float32),
      grass + (np.array(style.dirt, np.float32) - grass) * shade,
      np.array([style.glass, (210, 205, 195), (30, 34, 40), (22, 22, 22)], np.float32)])


_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                       [0, 4], [1, 5], [2, 6], [3, 7]])
_CORNER_BITS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.float64)


class Renderer:
  """Renders the world from a camera pose; fixed intrinsics and image size.

  Every ground or box pixel gets a palette index and a scalar (texture x shading x fog
  transmittance); the colour is composed once for the whole image, the sky is drawn on top.
  """

  def __init__(self, world: World, K: np.ndarray, image_size: tuple[int, int]):
    self.world = world
    self.K = np.asarray(K, np.float64)
    self.width, self.height = int(image_size[0]), int(image_size[1])
    w, h = self.width, self.height
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    # Camera-frame rays with z = 1 (pixel centres at integer coordinates), so the ray parameter
    # is the z-depth.
    d = np.stack([u.ravel(), v.ravel(), np.ones(w * h)], 0)
    rays = np.linalg.solve(self.K, d)
    self.ray_x = rays[0].astype(np.float32)  # [H*W]
    self.ray_y = rays[1].astype(np.float32)
    self.ray_norm = np.linalg.norm(rays, axis=0).astype(np.float32)  # range per unit z-depth
    # Pixel angular size (rad) for the mip footprint.
    self.pixel_angle = (1.0 / self.K[0, 0] / self.ray_norm).astype(np.float32)
    r2 = ((u - self.K[0, 2]) ** 2 + (v - self.K[1, 2]) ** 2) / (self.K[0, 0] ** 2)
    self.vignette = (1.0 / (1.0 + 0.35 * r2) ** 2).astype(np.float32)[..., None]  # [H, W, 1]
    noise_rng = np.random.default_rng([world.seed, 313])
    self.noise = noise_rng.normal(0.0, 1.6, (h + 64, w + 64, 3)).astype(np.float32)
    self.blur_sigma = 0.6 * max(w / IMAGE_SIZE[0], 0.25)
    self.palette = _palette(world.style)
    self.sky_horizon = np.array(world.style.sky_horizon, np.float32)
    self.sky_zenith = np.array(world.style.sky_zenith, np.float32)

  # -----------------------------------------------------------------------------------------
  def render(self, cam_to_world: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Linear RGB and buffers for one camera pose.

    Args:
      cam_to_world: f64[4, 4] camera (x right, y down, z forward) -> city frame.
    Returns:
      rgb f32[H, W, 3] (0-255, before exposure/noise) and aux: depth f32[H, W] (z-depth, inf for
      sky), obj i32[H, W] (index into aux["boxes"], -1 ground/sky), boxes (the candidate Boxes).
    """
    rot = np.asarray(cam_to_world[:3, :3], np.float64)
    centre = np.asarray(cam_to_world[:3, 3], np.float64)
    rays, inv, depth = self._trace_ground(rot, centre)
    boxes = self.world.boxes_near(centre[:2], CULL_BUILDING_M)
    lo_rel = (boxes.lo - centre).astype(np.float32)  # [B, 3] box bounds relative to the camera
    hi_rel = (boxes.hi - centre).astype(np.float32)
    obj, entry_axis = self._trace_boxes(boxes, rot, centre, lo_rel, hi_rel, inv, depth)
    depth_f, obj_f = depth.reshape(-1), obj.reshape(-1)
    finite = depth_f < np.inf
    src, scale, unfogged = self._shade(boxes, lo_rel, hi_rel, rays, depth_f, obj_f,
                                       entry_axis.reshape(-1), finite, centre)
    # Distance fog into the horizon colour (the sky gets its own colour in `_compose`).
    trans = np.exp(np.where(finite, depth_f, np.float32(0.0)) * self.ray_norm *
                   np.float32(-1.0 / FOG_M))
    if unfogged.size:
      trans[unfogged] = 1.0
    scale *= trans
    out = self._compose(boxes, src, scale, trans, rays, np.flatnonzero(~finite), centre)
    return out, {"depth": depth, "obj": obj, "boxes": boxes}

  def _trace_ground(self, rot: np.ndarray, centre: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(city-frame rays f32[3, H*W] in z-depth units, their inverse, ground z-depth f32[H, W]).

    The ground depth (ray-plane, inf beyond `GROUND_FAR_M` and above the horizon) is the
    z-buffer that `_trace_boxes` writes into.
    """
    r32 = rot.astype(np.float32)
    # City-frame ray directions (z-depth units): rot @ (x, y, 1) per pixel.
    rays = np.empty((3, self.width * self.height), np.float32)
    for a in range(3):
      np.multiply(self.ray_x, r32[a, 0], out=rays[a])
      rays[a] += self.ray_y * r32[a, 1]
      rays[a] += r32[a, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
      inv = np.float32(1.0) / rays
      t_ground = np.where(rays[2] < -1e-6, np.float32(-centre[2]) * inv[2], np.float32(np.inf))
    t_ground[t_ground * self.ray_norm > GROUND_FAR_M] = np.inf
    return rays, inv, t_ground.reshape(self.height, self.width)

  def _trace_boxes(self, boxes: Boxes, rot: np.ndarray, centre: np.ndarray, lo_rel: np.ndarray,
                   hi_rel: np.ndarray, inv: np.ndarray, depth: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Ray-box slab tests front to back on each box's screen rectangle, updating `depth`.

    Returns (obj i32[H, W] box index or -1, entry axis i8[H, W] of the face each box pixel is
    seen through).
    """
    h, w = self.height, self.width
    order, rects, zmin = self._visible_boxes(boxes, rot, centre)
    obj = np.full((h, w), -1, np.int32)
    entry_axis = np.zeros((h, w), np.int8)  # axis of the face each box pixel is seen through
    inv3 = inv.reshape(3, h, w)
    for b in order:
      r0, r1, c0, c1 = rects[b]
      dreg = depth[r0:r1, c0:c1]
      if dreg.max() <= zmin[b]:
        continue  # everything in its rectangle is already nearer
      ia = inv3[:, r0:r1, c0:c1]  # [3, h', w'] slab test
      ta = lo_rel[b][:, None, None] * ia
      tb = hi_rel[b][:, None, None] * ia
      t_in = np.minimum(ta, tb)  # slab entries per axis; the ray enters the box at their max
      in01 = np.maximum(t_in[0], t_in[1])
      t_near = np.maximum(in01, t_in[2])
      t_far = np.maximum(ta, tb).min(axis=0)
      hit = (t_near <= t_far) & (t_near > NEAR_M) & (t_near < dreg)
      np.copyto(dreg, t_near, where=hit)
      np.copyto(obj[r0:r1, c0:c1], b, where=hit)
      axis = np.where(t_in[2] > in01, np.int8(2), (t_in[1] > t_in[0]).view(np.int8))
      np.copyto(entry_axis[r0:r1, c0:c1], axis, where=hit)
    return obj, entry_axis

  def _visible_boxes(self, boxes: Boxes, rot: np.ndarray, centre: np.ndarray):
    """Boxes inside the cull radius whose near-clipped projection meets the image.

    Returns (order front to back, rects i64[B, 4] (r0, r1, c0, c1), zmin f64[B] nearest z-depth).
    """
    nb = len(boxes)
    if nb == 0:
      return np.zeros(0, np.int64), np.zeros((0, 4), np.int64), np.zeros(0)
    # Distance from the camera to the box (0 inside), per kind cull radius.
    gap = np.maximum(np.maximum(boxes.lo - centre, centre - boxes.hi), 0.0)
    dist = np.linalg.norm(gap, axis=1)
    radius = np.where(boxes.kind == BUILDING, CULL_BUILDING_M,
                      np.where(boxes.kind == FLAT, np.inf, CULL_SMALL_M))
    pts, valid = _near_clipped_corners(boxes, rot, centre)
    z = np.where(valid, np.maximum(pts[..., 2], NEAR_M), 1.0)
    u = self.K[0, 0] * pts[..., 0] / z + self.K[0, 1] * pts[..., 1] / z + self.K[0, 2]
    v = self.K[1, 1] * pts[..., 1] / z + self.K[1, 2]
    umin = np.where(valid, u, np.inf).min(1)
    umax = np.where(valid, u, -np.inf).max(1)
    vmin = np.where(valid, v, np.inf).min(1)
    vmax = np.where(valid, v, -np.inf).max(1)
    zmin = np.where(valid, pts[..., 2], np.inf).min(1)
    # Pixel centres sit at integer coordinates; one pixel of slack, clipped to the image.
    with np.errstate(invalid="ignore"):
      c0 = np.clip(np.floor(umin), 0, self.width).astype(np.int64)
      c1 = np.clip(np.ceil(umax) + 1, 0, self.width).astype(np.int64)
      r0 = np.clip(np.floor(vmin), 0, self.height).astype(np.int64)
      r1 = np.clip(np.ceil(vmax) + 1, 0, self.height).astype(np.int64)
    keep = valid.any(1) & (dist < radius) & (c1 > c0) & (r1 > r0)
    order = np.flatnonzero(keep)
    order = order[np.argsort(zmin[order], kind="stable")]
    rects = np.stack([r0, r1, c0, c1], axis=1)
    return order, rects, zmin

  # -----------------------------------------------------------------------------------------
  def _shade(self, boxes: Boxes, lo_rel: np.ndarray, hi_rel: np.ndarray, rays: np.ndarray,
             depth_f: np.ndarray, obj_f: np.ndarray, entry_axis_f: np.ndarray,
             finite: np.ndarray, centre: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(palette index i32[H*W], scale f32[H*W] before fog, flat indices of unfogged pixels)."""
    ground = np.flatnonzero(finite & (obj_f < 0))
    solid = np.flatnonzero(obj_f >= 0)
    src = np.zeros(self.width * self.height, np.int32)  # palette index per pixel
    scale = np.zeros(self.width * self.height, np.float32)  # texture x shading (x fog later)
    src[ground], scale[ground] = self._shade_ground(rays[:, ground], depth_f[ground], centre,
                                                    ground)
    unfogged = np.zeros(0, np.int64)
    if solid.size:
      src[solid], scale[solid], unfogged = self._shade_boxes(
          boxes, lo_rel, hi_rel, obj_f[solid], entry_axis_f[solid], rays[:, solid],
          depth_f[solid], centre)
      unfogged = solid[unfogged]
    return src, scale, unfogged

  def _compose(self, boxes: Boxes, src: np.ndarray, scale: np.ndarray, trans: np.ndarray,
               rays: np.ndarray, sky: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """f32[H, W, 3]: palette colour x scale, fogged into the horizon colour, sky on top."""
    w, h = self.width, self.height
    # Per colour plane (1-D ops; numpy is slow on [N, 3] broadcasts).
    palette = np.ascontiguousarray(
        np.concatenate([self.palette, boxes.color]).astype(np.float32).T)
    fog = np.float32(1.0) - trans
    planes = np.empty((3, w * h), np.float32)
    for c in range(3):
      np.take(palette[c], src, out=planes[c])
      planes[c] *= scale
      planes[c] += self.sky_horizon[c] * fog
    if sky.size:
      planes[:, sky] = self._shade_sky(rays[:, sky], centre)
    return cv2.merge([planes[c].reshape(h, w) for c in range(3)])

  def _shade_sky(self, rays: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """f32[3, n] sky colour planes: horizon-to-zenith gradient and clouds."""
    norm = np.sqrt(rays[0] * rays[0] + rays[1] * rays[1] + rays[2] * rays[2])
    el = rays[2] / norm
    mix = np.clip(el * np.float32(2.5), 0.0, 1.0)[None]
    col = self.sky_horizon[:, None] + (self.sky_zenith - self.sky_horizon)[:, None] * mix
    # Clouds on a plane 800 m up (they move very slightly with translation, like real ones).
    up = np.flatnonzero(rays[2] > 0.02 * norm)
    if up.size:
      k = np.float32(800.0 - centre[2]) / rays[2, up]
      dx, dy = k * rays[0, up], k * rays[1, up]
      origin = (float(centre[0]), float(centre[1]))
      world = self.world
      dens = world.coarse.sample(dx, dy, 2, origin) + 0.6 * world.mid.sample(
          dx * 0.2, dy * 0.2, 7, (origin[0] * 0.2, origin[1] * 0.2))
      # Faded towards the horizon, where the cloud plane would alias into fine stripes.
      fade = np.clip(el[up] * np.float32(5.0) - np.float32(0.1), 0.0, 1.0)
      cloud = (np.clip(dens * np.float32(0.45) - np.float32(0.1), 0.0, 0.85) * fade)[None]
      col[:, up] += (np.float32(235.0) - col[:, up]) * cloud
    return col

  # -----------------------------------------------------------------------------------------
  def _shade_ground(self, rays: np.ndarray, t: np.ndarray, centre: np.ndarray,
                    flat_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(palette index i32[n], scale f32[n]) of ground pixels with rays f32[3, n], z-depth t."""
    if t.size == 0:
      return np.zeros(0, np.int32), np.zeros(0, np.float32)
    origin = (float(centre[0]), float(centre[1]))
    dx = t * rays[0]  # f32 offsets from the camera; absolute positions only through `origin`
    dy = t * rays[1]
    # Mip level of the 2 cm tile from the pixel footprint: lateral size / grazing^(1/4), between
    # the lateral and the (stretched) longitudinal size; sharp near, a little aliasing far.
    norm = self.ray_norm[flat_index]
    lateral = t * norm * self.pixel_angle[flat_index]
    grazing = np.maximum(-rays[2] / norm, np.float32(1e-3))
    foot = lateral / np.sqrt(np.sqrt(grazing))
    fine, mid, coarse = _ground_textures(self.world, dx, dy, foot, origin)
    road, near_d, marking, centre_line = _road_marks(self.world, dx, dy, origin)
    return _ground_materials(self.world, dx, dy, origin, foot, fine, mid, coarse, road, near_d,
                             marking, centre_line)

  # -----------------------------------------------------------------------------------------
  def _shade_boxes(self, boxes: Boxes, lo_rel: np.ndarray, hi_rel: np.ndarray, ids: np.ndarray,
                   axis: np.ndarray, rays: np.ndarray, t: np.ndarray, centre: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(palette index i32[n], scale f32[n], indices of unlit/unfogged FLAT pixels) of box pixels.

    `axis` i8[n] is the axis of the face each ray entered through (from the slab test); the ray
    enters the high face when it travels towards -axis.
    """
    world = self.world
    px, py, pz = t * rays[0], t * rays[1], t * rays[2]  # hit points relative to the camera
    ax0 = axis == 0
    vertical = axis < 2
    ray_on_axis = np.where(ax0, rays[0], np.where(vertical, rays[1], rays[2]))
    face = axis + np.int8(3) * (ray_on_axis < 0).view(np.int8)  # 0-2: low faces, 3-5: high
    kind = np.take(boxes.kind, ids)
    z = pz + np.float32(centre[2])  # height above the ground
    below_top = np.take(hi_rel[:, 2], ids) - pz  # metres under the box top
    # Facade coordinates: horizontal offset from the box corner (y on x-faces, x otherwise).
    along = np.where(ax0, py - np.take(lo_rel[:, 1], ids), px - np.take(lo_rel[:, 0], ids))
    # Detail texture: the 16 cm tile (times the style's facade scale) in box coordinates (level 2
    # beyond 50 m against aliasing); a per-box offset decorrelates neighbouring boxes.
    offset = (np.arange(len(boxes), dtype=np.float32) * np.float32(37.3))
    key = along + np.take(offset, ids)
    zkey = z + np.float32(7.0) * face.astype(np.float32)
    facade = world.facade_tile
    tex = facade.sample(key, zkey, 0, rotate=False)
    far = np.flatnonzero(t >= 50.0)
    if far.size:
      tex[far] = facade.sample(key[far], zkey[far], 2, rotate=False)
    scale = np.float32(1.0) + np.float32(0.12 * world.style.facade_contrast) * tex
    src = ids.astype(np.int32) + _BOX_COLOR0

    param = np.take(np.ascontiguousarray(boxes.param.T), ids, axis=1)  # [4, n]
    bld = (kind == BUILDING) & vertical
    if bld.any():
      _paint_facades(src, scale, bld, param, tex, along, z, below_top)
    car = kind == CAR
    if car.any():
      cabin = car & (param[0] > 0.5)
      above_bottom = pz - np.take(lo_rel[:, 2], ids)
      src[cabin & vertical & (above_bottom > 0.05) & (below_top > 0.08)] = CAR_GLASS  # windows
      src[car & ~cabin & (z < 0.3)] = WHEEL
    canopy = np.flatnonzero(kind == CANOPY)
    if canopy.size:
      leaves = world.fine.sample(along[canopy] * 0.3, z[canopy] * 0.3 + 5.0 * face[canopy], 2)
      scale[canopy] = np.clip(0.75 + 0.35 * leaves, 0.3, 1.4)

    # Lambert shading: the normal of face f is +-e_axis, so n . sun is a six-entry table.
    sun = world.sun
    lambert = np.concatenate([-sun, sun]).clip(0.0, None).astype(np.float32)
    scale *= np.float32(0.58) + np.float32(0.42) * lambert[face]
    flat = np.flatnonzero(kind == FLAT)
    scale[flat] = 1.0  # unlit (and unfogged, see render): geometry tests
    return src, scale, flat

  # -----------------------------------------------------------------------------------------
  def finish(self, rgb: np.ndarray, gain: float, noise_rng: np.random.Generator) -> np.ndarray:
    """u8[H, W, 3]: optics blur, exposure gain, vignetting, sensor noise, quantisation."""
    img = cv2.GaussianBlur(rgb, (0, 0), self.blur_sigma)
    oy, ox = noise_rng.integers(0, 64, 2)
    img *= np.float32(gain) * self.vignette
    img += self.noise[oy:oy + self.height, ox:ox + self.width]
    return cv2.convertScaleAbs(img)  # rounds and saturates to u8 (values are >= 0 before noise)


def _near_clipped_corners(boxes: Boxes, rot: np.ndarray, centre: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
  """(points f64[B, 20, 3], valid bool[B, 20]): each box's 8 corners in the camera frame and
  the 12 points where its edges cross the near plane; valid: in front of it / crossing it."""
  # [B, 8, 3] corners in the city frame.
  corners = boxes.lo[:, None, :] + _CORNER_BITS[None] * (boxes.hi - boxes.lo)[:, None, :]
  cam = (corners - centre) @ rot  # [B, 8, 3] camera frame (rot^T applied to rows)
  za, zb = cam[:, _BOX_EDGES[:, 0], 2], cam[:, _BOX_EDGES[:, 1], 2]  # [B, 12]
  crosses = (za - NEAR_M) * (zb - NEAR_M) < 0
  with np.errstate(divide="ignore", invalid="ignore"):
    f = np.where(crosses, (NEAR_M - za) / (zb - za), 0.0)[..., None]
  cut = cam[:, _BOX_EDGES[:, 0]] + f * (cam[:, _BOX_EDGES[:, 1]] - cam[:, _BOX_EDGES[:, 0]])
  pts = np.concatenate([cam, cut], axis=1)  # [B, 20, 3]
  valid = np.concatenate([cam[..., 2] >= NEAR_M, crosses], axis=1)  # [B, 20]
  return pts, valid


def _ground_textures(world: World, dx: np.ndarray, dy: np.ndarray, foot: np.ndarray,
                     origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(fine, mid, coarse) f32[n] ground texture samples; fine and mid at the footprint's mip."""
  fine_tile, mid_tile, coarse_tile = world.ground_tiles
  n = dx.size
  num_levels = len(fine_tile.levels)
  level = np.clip(np.log2(np.maximum(foot * np.float32(1.0 / fine_tile.texel_m), 1.0)) + 0.5,
                  0, num_levels - 1).astype(np.int8)
  order = np.argsort(level, kind="stable")
  bounds = np.searchsorted(level[order], np.arange(num_levels + 1))
  fine = np.empty(n, np.float32)
  mid = np.empty(n, np.float32)
  mid_shift = int(round(math.log2(mid_tile.texel_m / fine_tile.texel_m)))
  for lvl in range(num_levels):
    sel = order[bounds[lvl]:bounds[lvl + 1]]
    if sel.size:
      sx, sy = dx[sel], dy[sel]
      fine[sel] = fine_tile.sample(sx, sy, lvl, origin)
      mid[sel] = mid_tile.sample(sx, sy, lvl - mid_shift, origin)
  coarse = coarse_tile.sample(dx, dy, 0, origin)
  return fine, mid, coarse


def _road_marks(world: World, dx: np.ndarray, dy: np.ndarray, origin: tuple[float, float]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """(on a road, distance to the nearest road centre line, other markings, centre line)."""
  # Offsets from the nearest road centre lines (line positions relative to the camera).
  adx = world.road_offsets_rel(dx, origin[0], 0)
  ady = world.road_offsets_rel(dy, origin[1], 1)
  on_ns = adx < ROAD_HALF_M  # on a north-south road (it runs along y)
  on_ew = ady < ROAD_HALF_M
  road = on_ns | on_ew
  near_d = np.minimum(adx, ady)
  # Lane markings on road segments (not inside intersections): lateral offset `lat`,
  # longitudinal world coordinate `lon`, distance `to_x` from the crossing road's kerb.
  seg = on_ns ^ on_ew
  lat = np.where(on_ns, adx, ady)
  lon = np.where(on_ns, dy + np.float32(origin[1] % 9.0), dx + np.float32(origin[0] % 9.0))
  to_x = np.where(on_ns, ady, adx) - np.float32(ROAD_HALF_M)
  inner = lat < LANE_EDGE_M
  style = world.style
  centre_line = seg & (lat < 0.08) & (to_x > 6.0)
  if style.centre_line == "dashed":
    centre_line &= lon - np.floor(lon * np.float32(1 / 9.0)) * np.float32(9.0) < 3.0
  elif style.centre_line == "none":
    centre_line[:] = False
  marking = np.zeros(dx.size, bool)  # the other markings (disjoint from the centre line)
  if style.edge_lines:
    marking |= (np.abs(lat - LANE_EDGE_M) < 0.07) & (to_x > 1.0)
  if style.crossings:
    marking |= inner & (to_x > 1.0) & (to_x < 1.5)  # stop lines
    marking |= inner & (to_x > 2.0) & (to_x < 5.0) & (lat - np.floor(lat) < 0.5)  # zebras
  marking &= seg
  return road, near_d, marking, centre_line


def _ground_materials(world: World, dx, dy, origin, foot, fine, mid, coarse, road, near_d, marking,
                      centre_line) -> tuple[np.ndarray, np.ndarray]:
  """(palette index, scale) of asphalt, sidewalk slabs and kerbs, yards, markings; sun-lit."""
  src = np.full(dx.size, ASPHALT, np.int32)
  contrast = world.style.asphalt_contrast
  scale = np.float32(1.0) + np.float32(0.24 * contrast) * fine + \
      np.float32(0.14 * contrast) * mid + np.float32(0.06 * contrast) * coarse
  walk = np.flatnonzero(~road & (near_d < ROAD_HALF_M + SIDEWALK_M))
  if walk.size:
    # Concrete slabs with joints every 1.25 m (joints fade once a pixel covers 5 cm).
    wx = dx[walk] + np.float32(origin[0] % 1.25)
    wy = dy[walk] + np.float32(origin[1] % 1.25)
    jx = wx - np.floor(wx * np.float32(0.8)) * np.float32(1.25)
    jy = wy - np.floor(wy * np.float32(0.8)) * np.float32(1.25)
    joint = ((jx < 0.03) | (jy < 0.03)) & (foot[walk] < 0.05)
    scale[walk] = (1.0 + np.float32(0.09) * fine[walk] + np.float32(0.08) * mid[walk]) * \
        np.where(joint, np.float32(0.72), np.float32(1.0))
    src[walk] = np.where(near_d[walk] < ROAD_HALF_M + 0.2, KERB, SIDEWALK)
  yard = np.flatnonzero(~road & (near_d >= ROAD_HALF_M + SIDEWALK_M))
  if yard.size:
    m = mid[yard]
    dirt = np.clip(0.5 + 0.5 * m + 0.4 * coarse[yard], 0.0, 1.0)
    src[yard] = YARD + (dirt * np.float32(_YARD_SHADES - 1) + np.float32(0.5)).astype(np.int32)
    scale[yard] = 1.0 + np.float32(0.22) * fine[yard] + np.float32(0.12) * m
  for mask, material in ((marking, MARKING), (centre_line, CENTRE_MARKING)):
    mark = np.flatnonzero(mask)
    if mark.size:
      src[mark] = material
      scale[mark] = 1.0 + np.float32(0.05) * fine[mark]
  scale *= np.float32(0.62 + 0.38 * max(float(world.sun[2]), 0.0))
  return src, scale


def _paint_facades(src: np.ndarray, scale: np.ndarray, bld: np.ndarray, param: np.ndarray,
                   tex: np.ndarray, along: np.ndarray, z: np.ndarray, below_top: np.ndarray
                   ) -> None:
  """Window grids with sills, shop fronts and the cornice band on building walls (in place)."""
  spacing, win_w, floor_h, shop = param
  spacing = np.where(bld, spacing, np.float32(1.0))
  floor_h = np.where(bld, floor_h, np.float32(1.0))
  wu = np.abs(along - np.floor(along / spacing) * spacing - np.float32(0.5) * spacing)
  wz = z - np.floor(z / floor_h) * floor_h
  storey = bld & (z > floor_h) & (below_top > 0.8)
  half = np.float32(0.5) * win_w
  window = storey & (wu < half) & (wz > 0.9) & (wz < 0.9 + 0.5 * floor_h)
  shop_u = along - np.floor(along * np.float32(0.2)) * np.float32(5.0)
  window |= bld & (shop > 0.5) & (z > 0.4) & (z < 2.8) & (shop_u > 0.6)  # shop fronts
  sill = storey & (wz > 0.8) & (wz < 0.9) & (wu < half + np.float32(0.1))
  np.copyto(src, GLASS, where=window)
  np.copyto(scale, np.float32(1.0) + np.float32(0.5) * np.clip(tex, -1.0, 1.0), where=window)
  np.copyto(src, SILL, where=sill)
  scale[bld & (below_top < 0.5)] *= np.float32(0.8)  # cornice band at the roof line


def render_image(renderer: Renderer, cam2_to_world: np.ndarray, gain: float, seed: int,
                 seq_index: int, frame: int) -> np.ndarray:
  """u8[H, W, 3] RGB of one frame (deterministic in seed, sequence and frame)."""
  rgb, _ = renderer.render(cam2_to_world)
  return renderer.finish(rgb, gain, np.random.default_rng([seed, seq_index, frame, 77]))
