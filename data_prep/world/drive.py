"""The drives: one car-like trajectory per sequence, inside the sequence's district of the city.

A drive is planned in named steps (`_drive`): a random route on the road grid (`_plan_route`), the
right-lane path along it, sampled every 5 cm, with 90 degree turns of a smooth (sin^2) curvature
profile and planned stops at intersections (`_lane_path`), a slight lateral wander within the lane
(`_wander`), a speed profile of 0-15 m/s with bounded acceleration and braking (`_speed_profile`)
and the clock that dwells at the stops (`_clock`), sampled at 10 Hz (`_sample_frames`); then the
body motion: acceleration pitch, and with ``shake`` NCLT-like pitch/roll vibration
(`_body_motion`), and with ``exposure`` frame-to-frame gain changes (`_exposure_gain`). Every
step draws from one generator in this order, so a drive depends on (seed, sequence) alone.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from data_prep.world.camera import CAMERA_HEIGHT_M, FRAME_RATE_HZ
from data_prep.world.city import LANE_OFFSET_M, ROAD_HALF_M, World

TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
TEST_SEQUENCES = ("09", "10")
SEQUENCES = TRAIN_SEQUENCES + TEST_SEQUENCES
# Frames per sequence (10 Hz). Test sequences drive >= 1 km each (checked by the tests), so every
# devkit segment length 100-800 m is scored; training sequences are shorter and spread over nine
# separate districts. See DESIGN.md (data_prep.synthetic) for the totals.
DEFAULT_FRAMES = {"00": 400, "01": 400, "02": 400, "03": 400, "04": 400, "05": 400, "06": 400,
                  "07": 400, "08": 400, "09": 1400, "10": 1400}
MIN_TEST_PATH_M = 1050.0
# Road-index rectangles (i0, i1, j0, j1) inclusive: a route only uses roads inside its rectangle.
# Training districts tile road columns 0-9, test districts use 12-16: >= 3 blocks (~300 m) apart.
REGIONS = {
    "00": (0, 3, 0, 3), "01": (3, 6, 0, 3), "02": (6, 9, 0, 3),
    "03": (0, 3, 3, 6), "04": (3, 6, 3, 6), "05": (6, 9, 3, 6),
    "06": (0, 3, 6, 9), "07": (3, 6, 6, 9), "08": (6, 9, 6, 9),
    "09": (12, 16, 0, 4), "10": (12, 16, 5, 9),
}

_DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # heading index 0..3 = +x, +y, -x, -y
_SAMPLE_M = 0.05  # spacing of the dense lane path


@dataclasses.dataclass
class Trajectory:
  """Ego (camera-2 centre) poses in the city frame at 10 Hz."""

  ego_to_world: np.ndarray  # f64[N, 4, 4]
  speed: np.ndarray  # f64[N] m/s
  gain: np.ndarray  # f64[N] exposure gain


def path_length(traj: Trajectory) -> float:
  """Metres driven (planar polyline length of the ego positions)."""
  xy = traj.ego_to_world[:, :2, 3]
  return float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))


def make_trajectory(world: World, name: str, frames: int, seed: int = 0, *, shake: bool = False,
                    exposure: bool = False) -> Trajectory:
  """A car-like drive of `frames` frames inside the region of sequence `name`.

  Test sequences with at least their default frame count are redrawn (deterministically, next
  sub-seed) until they drive `MIN_TEST_PATH_M`, so that every devkit length up to 800 m is scored.
  """
  if name not in REGIONS:
    raise ValueError(f"unknown synthetic sequence {name!r}; known: {sorted(REGIONS)}")
  need = MIN_TEST_PATH_M if name in TEST_SEQUENCES and frames >= DEFAULT_FRAMES[name] else 0.0
  for attempt in range(64):
    rng = np.random.default_rng([seed, int(name), 5107, attempt])
    traj = _drive(world, name, frames, rng, shake=shake, exposure=exposure)
    if path_length(traj) >= need:
      return traj
  raise RuntimeError(f"synthetic sequence {name}: no route of {frames} frames reached {need} m")


def _drive(world: World, name: str, frames: int, rng: np.random.Generator, *, shake: bool,
           exposure: bool) -> Trajectory:
  """One draw of the drive of sequence `name` (the steps draw from `rng` in this order)."""
  need_m = frames / FRAME_RATE_HZ * 15.0 + 60.0  # at most 15 m/s: enough road for `frames`
  nodes, headings = _plan_route(world, REGIONS[name], need_m, rng)
  x, y, hd, kappa, stops = _lane_path(world, nodes, headings, need_m, rng)
  s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
  x, y, hd = _wander(x, y, hd, kappa, s, rng)
  v, dwells = _speed_profile(s, kappa, stops, rng)
  s_aug, t_aug = _clock(s, v, dwells)
  times, px, py, yaw, speed, accel = _sample_frames(name, frames, s, x, y, hd, s_aug, t_aug)
  pitch, roll, bounce = _body_motion(times, speed, accel, shake, rng)
  gain = _exposure_gain(frames, rng) if exposure else np.ones(frames)
  return Trajectory(ego_to_world=_ego_poses(px, py, yaw, pitch, roll, bounce), speed=speed,
                    gain=gain)


def _plan_route(world: World, region: tuple[int, int, int, int], need_m: float,
                rng: np.random.Generator) -> tuple[list[np.ndarray], list[int]]:
  """(nodes, headings): a walk on the grid graph inside `region`, `need_m` + 200 m long.

  No U-turns: straight 40%, left/right 30% each (renormalised over the roads inside the region).
  `headings[k]` is the heading index leaving `nodes[k]`.
  """
  i0, i1, j0, j1 = region
  node = np.array([rng.integers(i0, i1 + 1), rng.integers(j0, j1 + 1)])
  heading = int(rng.integers(0, 4))
  nodes, headings = [node.copy()], []
  length = 0.0

  def inside(nd):
    return i0 <= nd[0] <= i1 and j0 <= nd[1] <= j1

  while length < need_m + 200.0:
    options, probs = [], []
    for turn, prob in ((0, 0.4), (1, 0.3), (-1, 0.3)):
      h = (heading + turn) % 4
      if inside(node + _DIRS[h]):
        options.append(h), probs.append(prob)
    if not options:  # dead end of the region (corner): the only way out is a turn back
      options, probs = [(heading + 1) % 4, (heading - 1) % 4], [0.5, 0.5]
      options = [h for h in options if inside(node + _DIRS[h])] or [(heading + 2) % 4]
      probs = [1.0] * len(options)
    probs = np.array(probs) / np.sum(probs)
    heading = int(options[rng.choice(len(options), p=probs)])
    nxt = node + _DIRS[heading]
    length += float(np.linalg.norm(world.node_xy(*nxt) - world.node_xy(*node)))
    headings.append(heading)
    nodes.append(nxt.copy())
    node = nxt
  return nodes, headings


def _lane_frame(h_idx: int) -> tuple[np.ndarray, np.ndarray]:
  """(forward unit vector, left normal) f64[2] of heading index `h_idx`."""
  e = _DIRS[h_idx].astype(np.float64)
  return e, np.array([-e[1], e[0]])


def _lane_point(nd_xy: np.ndarray, h_idx: int, lam: float) -> np.ndarray:
  """The right-lane point `lam` metres past intersection `nd_xy` along heading `h_idx`."""
  e, nrm = _lane_frame(h_idx)
  return nd_xy + lam * e - LANE_OFFSET_M * nrm


def _turn_profile(d: float, steps: int = 4000) -> tuple[float, np.ndarray]:
  """Arc length L of a 90-degree sin^2-curvature turn whose corner offset is `d`, and the unit
  shape: f64[steps + 1, 3] (forward, lateral, heading) for a left turn of length 1 (scale by L)."""
  s = np.linspace(0.0, 1.0, steps + 1)
  # kappa(s) = pi sin^2(pi s) on a unit length: heading = integral = pi/2 (s - sin(2 pi s)/(2 pi)).
  heading = 0.5 * math.pi * (s - np.sin(2 * math.pi * s) / (2 * math.pi))
  ds = 1.0 / steps
  fwd = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)])
  lat = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)])
  unit_d = fwd[-1]  # == lat[-1] by symmetry
  return d / unit_d, np.stack([fwd, lat, heading], 1)


def _straight_samples(p0: np.ndarray, p1: np.ndarray, h: float) -> tuple[np.ndarray, ...]:
  """(x, y, heading, curvature) samples of the straight piece p0 -> p1 (p1 excluded)."""
  seg = np.linalg.norm(p1 - p0)
  m = max(int(seg / _SAMPLE_M), 1)
  s = np.arange(m) / m
  return p0[0] + s * (p1[0] - p0[0]), p0[1] + s * (p1[1] - p0[1]), np.full(m, h), np.zeros(m)


def _turn_samples(t_start: np.ndarray, h_in: int, sign: float, d: float, h_angle: float
                  ) -> tuple[float, tuple[np.ndarray, ...]]:
  """(arc length, (x, y, heading, curvature) samples) of a turn from `t_start` (sign +1 left)."""
  arc, shape = _turn_profile(d)
  e, nrm = _lane_frame(h_in)
  m = max(int(arc / _SAMPLE_M), 2)
  idx = np.linspace(0, len(shape) - 1, m + 1)[:-1]
  fwd = np.interp(idx, np.arange(len(shape)), shape[:, 0]) * arc
  lat = np.interp(idx, np.arange(len(shape)), shape[:, 1]) * arc * sign
  hed = np.interp(idx, np.arange(len(shape)), shape[:, 2]) * sign
  return arc, (t_start[0] + fwd * e[0] + lat * nrm[0], t_start[1] + fwd * e[1] + lat * nrm[1],
               h_angle + hed, sign * math.pi / arc * np.sin(math.pi * idx / (len(shape) - 1)) ** 2)


def _lane_path(world: World, nodes: list[np.ndarray], headings: list[int], need_m: float,
               rng: np.random.Generator):
  """(x, y, heading, curvature) f64[M] of the right-lane path along the route, and the stops.

  The path is sampled every `_SAMPLE_M` metres and ends 50 m past `need_m` at the least; stops
  are (arc length, dwell seconds) at the stop line of 30% of the intersections, or just before
  the turn when the turn starts earlier. Turns: corner offsets 9-13 m left, 7-9 m right.
  """
  pieces = []
  stops = []
  cursor = _lane_point(world.node_xy(*nodes[0]), headings[0], rng.uniform(15.0, 40.0))
  h_angle = headings[0] * math.pi / 2
  h_current = headings[0]
  total = 0.0
  for k in range(1, len(headings)):
    h_in, h_out = headings[k - 1], headings[k]
    nd = world.node_xy(*nodes[k])
    turn = (h_out - h_in) % 4  # 0 straight, 1 left, 3 right
    stop_here = rng.random() < 0.3
    if turn == 0:
      if stop_here:
        stop_pt = _lane_point(nd, h_in, -(ROAD_HALF_M + 2.0))
        stops.append((total + np.linalg.norm(stop_pt - cursor), rng.uniform(1.0, 5.0)))
      continue
    d = rng.uniform(9.0, 13.0) if turn == 1 else rng.uniform(7.0, 9.0)
    lam = LANE_OFFSET_M - d if turn == 1 else -(LANE_OFFSET_M + d)
    t_start = _lane_point(nd, h_in, lam)
    pieces.append(_straight_samples(cursor, t_start, h_angle))
    total += np.linalg.norm(t_start - cursor)
    if stop_here:
      # At the stop line, or just before the turn when the turn starts earlier.
      stops.append((total - max(0.0, lam + ROAD_HALF_M + 2.0) - 0.5, rng.uniform(1.0, 5.0)))
    sign = 1.0 if turn == 1 else -1.0
    arc, samples = _turn_samples(t_start, h_in, sign, d, h_angle)
    pieces.append(samples)
    total += arc
    h_angle += sign * math.pi / 2
    cursor = _lane_point(nd, h_out, (LANE_OFFSET_M + d) if turn == 3 else (d - LANE_OFFSET_M))
    h_current = h_out
    if total > need_m:
      break
  end = cursor + _DIRS[h_current] * max(need_m - total + 50.0, 50.0)
  pieces.append(_straight_samples(cursor, end, h_angle))
  x, y, hd, kappa = (np.concatenate(column) for column in zip(*pieces))
  return x, y, hd, kappa, stops


def _wander(x: np.ndarray, y: np.ndarray, hd: np.ndarray, kappa: np.ndarray, s: np.ndarray,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Lateral wander within the lane: offset delta(s), heading += atan2(delta', 1 - kappa delta)."""
  amp, wl, ph = rng.uniform(0.08, 0.25), rng.uniform(60, 160), rng.uniform(0, 2 * math.pi)
  delta = amp * np.sin(2 * math.pi * s / wl + ph)
  ddelta = amp * 2 * math.pi / wl * np.cos(2 * math.pi * s / wl + ph)
  x = x - delta * np.sin(hd)
  y = y + delta * np.cos(hd)
  hd = hd + np.arctan2(ddelta, 1.0 - kappa * delta)
  return x, y, hd


def _speed_profile(s: np.ndarray, kappa: np.ndarray, stops: list[tuple[float, float]],
                   rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[int, float]]]:
  """(speed f64[M] at the path samples, (sample index, dwell seconds) of every stop).

  Per-stretch targets (7-15 m/s per ~150 m), a lateral-acceleration limit (3 m/s^2), zero at the
  stops (and at the start for 40% of the drives, which then stand 0.5-2 s); then acceleration
  (2.5 m/s^2) and braking (3.5 m/s^2) limits by forward/backward passes over v^2.
  """
  seg_breaks = np.sort(rng.uniform(0, s[-1], max(int(s[-1] / 150), 1)))
  targets = rng.uniform(7.0, 15.0, len(seg_breaks) + 1)
  v_lim = targets[np.searchsorted(seg_breaks, s)]
  v_lim = np.minimum(v_lim, np.sqrt(3.0 / np.maximum(np.abs(kappa), 1e-6)))
  dwells = []
  for pos, dwell in stops:
    i = int(np.clip(np.searchsorted(s, pos), 0, len(s) - 1))
    v_lim[i] = 0.0
    dwells.append((i, dwell))
  if rng.random() < 0.4:  # start standing
    v_lim[0] = 0.0
    dwells.append((0, rng.uniform(0.5, 2.0)))
  ds = np.diff(s)
  v2 = (v_lim ** 2).tolist()
  acc_step, brake_step = (2 * 2.5 * ds).tolist(), (2 * 3.5 * ds).tolist()
  for i in range(1, len(v2)):
    v2[i] = min(v2[i], v2[i - 1] + acc_step[i - 1])
  for i in range(len(v2) - 2, -1, -1):
    v2[i] = min(v2[i], v2[i + 1] + brake_step[i])
  return np.sqrt(np.array(v2)), dwells


def _clock(s: np.ndarray, v: np.ndarray, dwells: list[tuple[int, float]]
           ) -> tuple[np.ndarray, np.ndarray]:
  """(arc length, time) of the path samples, each stop's dwell inserted as a repeated sample."""
  ds = np.diff(s)
  dt = ds / np.maximum(0.5 * (v[1:] + v[:-1]), 1e-3)
  t_path = np.concatenate([[0.0], np.cumsum(dt)])
  s_aug, t_aug = s.copy(), t_path.copy()
  for i, dwell in sorted(dwells, reverse=True):
    t_aug[i + 1:] += dwell
    s_aug = np.insert(s_aug, i + 1, s_aug[i])
    t_aug = np.insert(t_aug, i + 1, t_aug[i] + dwell)
  return s_aug, t_aug


def _sample_frames(name: str, frames: int, s: np.ndarray, x: np.ndarray, y: np.ndarray,
                   hd: np.ndarray, s_aug: np.ndarray, t_aug: np.ndarray):
  """(times, x, y, yaw, speed, acceleration) f64[frames] at 10 Hz along the timed path."""
  times = np.arange(frames) / FRAME_RATE_HZ
  if t_aug[-1] < times[-1]:
    raise RuntimeError(f"synthetic sequence {name}: the route is too short for {frames} frames")
  s_f = np.interp(times, t_aug, s_aug)
  px, py = np.interp(s_f, s, x), np.interp(s_f, s, y)
  yaw = np.interp(s_f, s, np.unwrap(hd))
  speed = np.gradient(s_f, times) if frames > 1 else np.zeros(1)
  accel = np.gradient(speed, times) if frames > 1 else np.zeros(1)
  return times, px, py, yaw, speed, accel


def _body_motion(times: np.ndarray, speed: np.ndarray, accel: np.ndarray, shake: bool,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(pitch, roll, bounce): nose up when accelerating; with `shake` vibration growing with speed.

  Shake: pitch ~1 deg and roll ~0.7 deg (3 sinusoids 0.6-3.5 Hz + noise each), +-1.5 cm bounce.
  """
  frames = len(times)
  pitch = -np.deg2rad(0.25) * _smooth(accel, 5)
  roll = np.zeros(frames)
  bounce = np.zeros(frames)
  if shake:
    amp_scale = 0.4 + 0.6 * np.clip(speed / 10.0, 0, 1.5)
    for arr, amp_deg in ((pitch, 1.0), (roll, 0.7)):
      for _ in range(3):
        f, phase = rng.uniform(0.6, 3.5), rng.uniform(0, 2 * math.pi)
        arr += np.deg2rad(amp_deg / 3) * amp_scale * np.sin(2 * math.pi * f * times + phase)
      arr += np.deg2rad(amp_deg * 0.3) * amp_scale * _smooth(rng.standard_normal(frames), 2)
    bounce = 0.015 * amp_scale * _smooth(rng.standard_normal(frames), 2)
  return pitch, roll, bounce


def _exposure_gain(frames: int, rng: np.random.Generator) -> np.ndarray:
  """f64[frames] gain: AR(1) log-gain (sigma 0.07 per frame) plus occasional 15-30% steps."""
  log_gain = np.zeros(frames)
  for i in range(1, frames):
    log_gain[i] = 0.85 * log_gain[i - 1] + rng.normal(0, 0.07)
    if rng.random() < 0.02:  # an auto-exposure step
      log_gain[i] += rng.choice([-1, 1]) * rng.uniform(0.15, 0.3)
  return np.exp(np.clip(log_gain, -0.6, 0.6))


def _ego_poses(px: np.ndarray, py: np.ndarray, yaw: np.ndarray, pitch: np.ndarray,
               roll: np.ndarray, bounce: np.ndarray) -> np.ndarray:
  """f64[N, 4, 4] ego -> city: rotation Rz(yaw) Ry(pitch) Rx(roll), camera height + bounce."""
  poses = np.zeros((len(px), 4, 4))
  poses[:, :3, :3] = _rot_zyx(yaw, pitch, roll)
  poses[:, 0, 3], poses[:, 1, 3] = px, py
  poses[:, 2, 3] = CAMERA_HEIGHT_M + bounce
  poses[:, 3, 3] = 1.0
  return poses


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
  """Gaussian smoothing (edge padded) of a 1-D signal."""
  if len(x) < 2:
    return x.copy()
  radius = int(3 * sigma) + 1
  k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
  k /= k.sum()
  return np.convolve(np.pad(x, radius, mode="edge"), k, mode="valid")


def _rot_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
  """f64[N, 3, 3] R = Rz(yaw) Ry(pitch) Rx(roll)."""
  cy, sy = np.cos(yaw), np.sin(yaw)
  cp, sp = np.cos(pitch), np.sin(pitch)
  cr, sr = np.cos(roll), np.sin(roll)
  r = np.empty(yaw.shape + (3, 3))
  r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
  r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
  r[..., 2, 0], r[..., 2, 1], r[..., 2, 2] = -sp, cp * sr, cp * cr
  return r
