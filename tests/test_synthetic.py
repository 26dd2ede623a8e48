"""The synthetic KITTI-layout world: rendered geometry, trajectories, files, resumable generation."""

import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from data_prep import kitti_layout as kl
from data_prep import synthetic as S

FX, CX, CY = S.FX, S.CX, S.CY
H_CAM = S.CAMERA_HEIGHT_M


@pytest.fixture(scope="module")
def world():
  return S.World(0)


@pytest.fixture(scope="module")
def renderer(world):
  return S.Renderer(world, S.camera_matrices()["P2"][:, :3], S.IMAGE_SIZE)


def _rot_zyx(yaw, pitch, roll):
  cz, sz, cy, sy, cx, sx = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                            math.cos(roll), math.sin(roll))
  rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
  ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
  rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
  return rz @ ry @ rx


def _camera(xy, yaw=0.0, pitch=0.0, roll=0.0):
  """(cam -> city f64[4, 4], city -> cam) for an ego pose at height H_CAM."""
  ego = np.eye(4)
  ego[:3, :3] = _rot_zyx(yaw, pitch, roll)
  ego[:3, 3] = [xy[0], xy[1], H_CAM]
  # Camera axes in ego coordinates: x_cam = -y_ego, y_cam = -z_ego, z_cam = x_ego.
  cam_in_ego = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
  cam_to_city = ego @ cam_in_ego
  return cam_to_city, np.linalg.inv(cam_to_city)


def _project(city_to_cam, pts):
  """Pinhole projection of city points f64[N, 3] -> (u, v, z) with pixel centres at integers."""
  p = (city_to_cam[:3, :3] @ np.asarray(pts, float).T).T + city_to_cam[:3, 3]
  return FX * p[:, 0] / p[:, 2] + CX, FY_ * p[:, 1] / p[:, 2] + CY, p[:, 2]


FY_ = S.FY


def _lane_spot(world):
  """A point on the right lane, mid-block on an east-west road, heading +x."""
  a, b = world.node_xy(1, 1), world.node_xy(2, 1)
  return np.array([0.5 * (a[0] + b[0]) - 20.0, a[1] - S.LANE_OFFSET_M])


# ---------------------------------------------------------------------------------------------
# Rendered geometry against the pinhole model.


def test_box_projects_where_the_pinhole_model_says(world, renderer):
  spot = _lane_spot(world)
  colour = (13.0, 250.0, 77.0)
  lo, hi = (spot[0] + 12.0, spot[1] - 0.8, 0.0), (spot[0] + 13.0, spot[1] + 0.9, 2.5)
  world.extra = S.make_box(lo, hi, S.FLAT, colour)
  try:
    # Level camera: the front face (x = lo_x, 12 m ahead) is an axis-aligned rectangle.
    cam_to_city, city_to_cam = _camera(spot)
    rgb, aux = renderer.render(cam_to_city)
    box_id = len(aux["boxes"]) - 1
    corners = [(lo[0], lo[1], lo[2]), (lo[0], hi[1], hi[2])]
    u, v, z = _project(city_to_cam, corners)
    np.testing.assert_allclose(z, 12.0)
    u0, u1 = sorted(u)
    v0, v1 = sorted(v)
    assert (u1 - u0) == pytest.approx(FX * 1.7 / 12) and (v1 - v0) == pytest.approx(FX * 2.5 / 12)
    uu, vv = np.meshgrid(np.arange(S.IMAGE_SIZE[0]), np.arange(S.IMAGE_SIZE[1]))
    inside = (uu > u0 + 0.5) & (uu < u1 - 0.5) & (vv > v0 + 0.5) & (vv < v1 - 0.5)
    outside = (uu < u0 - 0.5) | (uu > u1 + 0.5) | (vv < v0 - 0.5) | (vv > v1 + 0.5)
    mask = aux["obj"] == box_id
    assert mask[inside].all() and not mask[outside].any()
    np.testing.assert_allclose(aux["depth"][inside], 12.0, rtol=1e-5)
    np.testing.assert_array_equal(rgb[inside], np.broadcast_to(colour, rgb[inside].shape))
    # The exact corner pixel: (ceil(u0), ceil(v0)) is the first pixel centre inside the face.
    cu, cv = int(math.ceil(u0 + 1e-9)), int(math.ceil(v0 + 1e-9))
    assert mask[cv, cu] and not mask[cv - 1, cu] and not mask[cv, cu - 1]

    # A yawed, pitched and rolled camera: the silhouette is the hull of the projected corners.
    cam_to_city, city_to_cam = _camera(spot + [4.0, -0.5], yaw=0.3, pitch=0.05, roll=-0.04)
    _, aux = renderer.render(cam_to_city)
    pts = np.array([[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zz in (lo[2], hi[2])])
    u, v, z = _project(city_to_cam, pts)
    assert (z > 1).all()
    hull = cv2.convexHull(np.stack([u, v], 1).astype(np.float32))
    r0, r1 = int(v.min()) - 3, int(v.max()) + 4
    c0, c1 = int(u.min()) - 3, int(u.max()) + 4
    mask = aux["obj"][r0:r1, c0:c1] == len(aux["boxes"]) - 1
    signed = np.array([[cv2.pointPolygonTest(hull, (float(c), float(r)), True)
                        for c in range(c0, c1)] for r in range(r0, r1)])
    assert mask[signed > 0.75].all() and not mask[signed < -0.75].any()
    assert (signed > 0.75).sum() > 500
  finally:
    world.extra = S.Boxes.empty()


def test_ground_depth_and_lane_line_positions(world, renderer):
  spot = _lane_spot(world)
  cam_to_city, _ = _camera(spot)
  rgb, aux = renderer.render(cam_to_city)
  # Ground at y_cam = +H: pixel row v sees it at z-depth H fy / (v - cy).
  for v in (200, 250, 300, 375):
    z = H_CAM * S.FY / (v - CY)
    for lateral in (-1.2, 0.0, 1.2):  # inside our lane, which nothing blocks
      u = int(round(CX + FX * lateral / z))
      assert aux["obj"][v, u] == -1
      assert aux["depth"][v, u] == pytest.approx(z, rel=1e-5)
  # The solid edge line 1.75 m to the right of the lane centre (lateral 3.5 m from the road
  # centre line) is bright at u = cx + fx 1.75 / z; asphalt 0.35 m to either side is dark.
  # Its bright run along the row is 0.14 m wide and centred there; the lane beside it is dark.
  brightness = rgb.mean(axis=2)
  for z in (7.0, 10.0, 16.0, 24.0):
    v = int(round(CY + S.FY * H_CAM / z))
    z_row = H_CAM * S.FY / (v - CY)
    u_line = CX + FX * 1.75 / z_row
    c0 = int(CX + FX * 1.2 / z_row)
    row = brightness[v, c0:int(CX + FX * 2.0 / z_row)]
    bright = np.flatnonzero(row > 150) + c0
    assert bright.size and np.all(np.diff(bright) == 1), (z, bright)  # one run
    assert abs(0.5 * (bright[0] + bright[-1]) - u_line) < 1.0, (z, bright, u_line)
    assert abs(bright.size - FX * 0.14 / z_row) <= 1.5, (z, bright.size, FX * 0.14 / z_row)
    lane = brightness[v, c0:int(CX + FX * 1.55 / z_row)]
    assert np.median(lane) < 110, (z, np.median(lane))


def test_image_is_a_textured_road_scene(world, renderer, tmp_path):
  traj = S.make_trajectory(world, "05", 60, 0)
  cam2, _ = S.cam_poses(traj)
  image = S.render_image(renderer, cam2[40], 1.0, 0, 5, 40)
  assert image.shape == (376, 1241, 3) and image.dtype == np.uint8
  gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
  # Road below the horizon in front of the car: grey asphalt; some sky at the top.
  road = image[340:376, 560:680].reshape(-1, 3).astype(float)
  assert 40 < road.mean() < 110 and np.abs(road.mean(0) - road.mean()).max() < 8
  sky = image[:60].reshape(-1, 3).astype(float)
  assert ((sky[:, 2] > sky[:, 0] + 10) & (sky[:, 2] > 150)).mean() > 0.02
  # Features at every scale: FAST corners on the full image, the ground half and the pyramid.
  fast = cv2.FastFeatureDetector_create(threshold=12)
  counts = []
  level = gray
  for _ in range(3):
    counts.append(len(fast.detect(level)))
    level = cv2.pyrDown(level)
  ground = len(fast.detect(gray[230:]))
  assert counts[0] > 1000 and counts[1] > 300 and counts[2] > 100 and ground > 400, (counts, ground)


def test_rendering_is_deterministic(world, renderer):
  traj = S.make_trajectory(world, "07", 3, 0)
  cam2, _ = S.cam_poses(traj)
  a = S.render_image(renderer, cam2[1], 1.0, 0, 7, 1)
  b = S.render_image(S.Renderer(S.World(0), renderer.K, S.IMAGE_SIZE), cam2[1], 1.0, 0, 7, 1)
  np.testing.assert_array_equal(a, b)
  c = S.render_image(S.Renderer(S.World(1), renderer.K, S.IMAGE_SIZE), cam2[1], 1.0, 1, 7, 1)
  assert np.abs(a.astype(int) - c).mean() > 5  # another seed is another city


# ---------------------------------------------------------------------------------------------
# Trajectories of the default set (no rendering).


@pytest.fixture(scope="module")
def default_trajectories(world):
  return {n: S.make_trajectory(world, n, S.DEFAULT_FRAMES[n], 0) for n in S.SEQUENCES}


def test_default_set_lengths_and_split(default_trajectories):
  for name in S.TEST_SEQUENCES:
    assert S.path_length(default_trajectories[name]) >= 1000.0
  train = np.concatenate([default_trajectories[n].ego_to_world[::5, :2, 3] for n in S.TRAIN_SEQUENCES])
  test = np.concatenate([default_trajectories[n].ego_to_world[::5, :2, 3] for n in S.TEST_SEQUENCES])
  gap = np.sqrt(((train[:, None] - test[None]) ** 2).sum(-1)).min()
  assert gap > 250.0  # test drives see no street that training saw (buildings cull at 130 m)
  total = sum(S.path_length(t) for t in default_trajectories.values())
  assert 4000 < total < 6000


def test_trajectories_drive_like_a_car(default_trajectories):
  stopped = turns = 0
  for name, traj in default_trajectories.items():
    e = traj.ego_to_world
    assert np.allclose(e[:, 2, 3], H_CAM)  # no shake: the camera stays 1.65 m up
    planar = kl.planar_from_pose(e)
    rel = kl.relative_3dof(planar[:-1], planar[1:])
    step = np.hypot(rel[:, 0], rel[:, 1])
    assert step.max() <= 1.5 + 1e-6  # <= 15 m/s at 10 Hz
    # Non-holonomic: the car moves along its heading (T_{t+1<-t} x < 0 when driving forward).
    moving = step > 0.05
    assert (rel[moving, 0] < 0).all() and (np.abs(rel[moving, 1]) < 0.08 * step[moving] + 0.01).all()
    dv = np.diff(step) * 10.0  # m/s per frame -> acceleration (m/s^2)
    assert np.abs(dv).max() * 10.0 < 6.0
    yaw_rate = np.abs(rel[:, 2])
    assert np.degrees(yaw_rate).max() < 6.0
    assert np.degrees(np.abs(np.diff(rel[:, 2]))).max() < 1.0  # smooth yaw rate (no kinks)
    stopped += int((step < 1e-3).sum())
    yaw = np.unwrap(planar[:, 2])
    turns += int(np.round(np.abs(yaw[-1] - yaw[0]) / (np.pi / 2)) > 0 or
                 np.ptp(yaw) > np.radians(80))
  assert stopped > 50 and turns >= 8


def test_shake_and_exposure_options(world):
  plain = S.make_trajectory(world, "03", 200, 0)
  shaky = S.make_trajectory(world, "03", 200, 0, shake=True, exposure=True)
  def roll_pitch(t):
    r = t.ego_to_world[:, :3, :3]
    return np.degrees(np.arctan2(r[:, 2, 1], r[:, 2, 2])), np.degrees(-np.arcsin(r[:, 2, 0]))
  roll, pitch = roll_pitch(plain)
  assert np.abs(roll).max() == 0 and np.abs(pitch).max() < 1.2
  roll, pitch = roll_pitch(shaky)
  assert 0.2 < roll.std() < 1.5 and 0.3 < pitch.std() < 2.0
  assert np.all(plain.gain == 1.0)
  assert np.std(np.diff(np.log(shaky.gain))) > 0.03
  np.testing.assert_allclose(shaky.ego_to_world[:, :2, 3], plain.ego_to_world[:, :2, 3], atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Files on disk: the KITTI layout, pose/image consistency, resumable generation, CLI.

SMALL = (620, 188)


@pytest.fixture(scope="module")
def small_root(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("synthetic"))
  summary = S.generate(out, ["04", "09"], frames=4, seed=0, workers=1, progress=False,
                       _image_size=SMALL)
  assert summary["generated"] == ["04", "09"] and summary["frames_rendered"] == 8
  return out


def test_generated_root_reads_as_kitti(small_root, world):
  assert kl.list_sequences(small_root) == ["04", "09"]
  seq = kl.load_sequence(small_root, "04", require_poses=True, check_images=True)
  assert seq.image_size == SMALL and len(seq.image_paths) == 4
  np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2, 0.3])
  s = SMALL[0] / 1241
  np.testing.assert_allclose(seq.K, [[FX * s, 0, (CX + 0.5) * s - 0.5],
                                     [0, S.FY * SMALL[1] / 376, (CY + 0.5) * SMALL[1] / 376 - 0.5],
                                     [0, 0, 1]], rtol=1e-12)
  # The camera-2 offset in metres does not depend on the resolution (KITTI's P2 column).
  native = np.linalg.solve([[FX, 0, CX], [0, S.FY, CY], [0, 0, 1]], S.P2_COLUMN)
  np.testing.assert_allclose(seq.cam2_offset, native, rtol=1e-9)
  calib = kl.read_calib(os.path.join(small_root, "sequences", "04", "calib.txt"))
  assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
  np.testing.assert_allclose(seq.cam0_poses[0], np.eye(4), atol=1e-12)
  # The reader's ego motion equals the generator's (camera 0 -> camera 2 -> ego round trip).
  traj = S.make_trajectory(world, "04", 4, 0)
  gen = kl.relative_6dof(traj.ego_to_world[:-1], traj.ego_to_world[1:])
  ego = seq.ego_poses()
  read = kl.relative_6dof(ego[:-1], ego[1:])
  np.testing.assert_allclose(read, gen, atol=1e-9)
  assert np.abs(read[:, 0, 3]).min() > 0.5  # the car is moving: the check has teeth
  with open(os.path.join(small_root, "sequences", "04", "synthetic.json")) as f:
    assert json.load(f)["frames"] == 4


def _bilinear(img, u, v):
  u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
  a, b = u - u0, v - v0
  return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1] +
          (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])


def test_poses_on_disk_explain_the_images(small_root, world):
  """Warp frame 0 into frame 3 with its depth and the pose read from disk: the photometric error
  is lowest at the pose on disk, against scale, lateral, rotation and sign perturbations."""
  seq = kl.load_sequence(small_root, "04", require_poses=True)
  img0 = kl.load_image_rgb(seq.image_paths[0]).astype(np.float32)
  img3 = kl.load_image_rgb(seq.image_paths[3]).astype(np.float32)
  traj = S.make_trajectory(world, "04", 4, 0)
  cam2_city, _ = S.cam_poses(traj, SMALL)
  _, aux = S.Renderer(world, seq.K, SMALL).render(cam2_city[0])
  depth = aux["depth"]
  gray = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)
  textured = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1)) > 20
  h, w = depth.shape
  uu, vv = np.meshgrid(np.arange(w), np.arange(h))
  ok = np.isfinite(depth) & (depth < 60) & textured
  pts = np.linalg.solve(seq.K, np.stack([uu[ok], vv[ok], np.ones(ok.sum())])) * depth[ok]

  def warp_error(t_3_0):
    q = t_3_0[:3, :3] @ pts + t_3_0[:3, 3:4]
    u3 = seq.K[0, 0] * q[0] / q[2] + seq.K[0, 2]
    v3 = seq.K[1, 1] * q[1] / q[2] + seq.K[1, 2]
    inside = (q[2] > 0.5) & (u3 > 1) & (u3 < w - 2) & (v3 > 1) & (v3 < h - 2)
    mapped = np.stack([_bilinear(img3[..., c], u3[inside], v3[inside]) for c in range(3)], -1)
    return np.median(np.abs(mapped - img0[ok][inside]))

  cam2 = seq.cam2_poses()
  true = np.linalg.inv(cam2[3]) @ cam2[0]
  assert np.linalg.norm(true[:3, 3]) > 1.5 and ok.sum() > 10000

  def perturbed(scale=1.0, shift=(0.0, 0.0, 0.0), yaw=0.0):
    t = true.copy()
    t[:3, 3] = t[:3, 3] * scale + shift
    t[:3, :3] = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                          [-math.sin(yaw), 0, math.cos(yaw)]]) @ t[:3, :3]  # about y_cam
    return t

  e_true = warp_error(true)
  others = {"none": warp_error(np.eye(4)), "sign": warp_error(perturbed(scale=-1.0)),
            "scale0.9": warp_error(perturbed(scale=0.9)), "scale1.1": warp_error(perturbed(scale=1.1)),
            "x+6cm": warp_error(perturbed(shift=(0.06, 0, 0))),
            "x-6cm": warp_error(perturbed(shift=(-0.06, 0, 0))),
            "yaw+0.2deg": warp_error(perturbed(yaw=0.0035)),
            "yaw-0.2deg": warp_error(perturbed(yaw=-0.0035))}
  assert e_true < 6.0 and e_true < 0.5 * others["none"] and e_true < 0.4 * others["sign"], others
  assert all(e_true < e for e in others.values()), (e_true, others)


def test_resume_atomic_and_parameter_check(tmp_path, monkeypatch):
  out = str(tmp_path)
  S.generate(out, ["01"], frames=3, workers=1, progress=False, _image_size=(155, 47))
  first = os.path.join(out, "sequences", "01", "image_2", "000000.png")
  stamp = os.stat(first).st_mtime_ns
  again = S.generate(out, ["01"], frames=3, workers=1, progress=False, _image_size=(155, 47))
  assert again["skipped"] == ["01"] and again["frames_rendered"] == 0
  assert os.stat(first).st_mtime_ns == stamp

  # Interrupted after rendering, before the commit: nothing reads as complete.
  def crash(*args, **kwargs):
    raise KeyboardInterrupt

  monkeypatch.setattr("data_prep.world.generate._finalise", crash)
  with pytest.raises(KeyboardInterrupt):
    S.generate(out, ["02"], frames=3, workers=1, progress=False, _image_size=(155, 47))
  monkeypatch.undo()
  assert kl.list_sequences(out) == ["01"]
  with pytest.raises(kl.KittiFormatError):
    kl.load_sequence(out, "02")
  partial = os.path.join(out, "sequences", ".02.partial", "image_2")
  assert len([f for f in os.listdir(partial) if f.endswith(".png")]) == 3
  resumed = S.generate(out, ["02"], frames=3, workers=1, progress=False, _image_size=(155, 47))
  assert resumed["generated"] == ["02"] and resumed["frames_rendered"] == 0  # frames reused
  assert kl.list_sequences(out) == ["01", "02"]
  assert not os.path.exists(os.path.join(out, "sequences", ".02.partial"))
  kl.load_sequence(out, "02", require_poses=True, check_images=True)

  with pytest.raises(ValueError, match=r"sequences.01: already generated with .*'frames': 3"):
    S.generate(out, ["01"], frames=4, workers=1, progress=False, _image_size=(155, 47))
  S.generate(out, ["01"], frames=4, workers=1, progress=False, overwrite=True, _image_size=(155, 47))
  assert len(kl.load_sequence(out, "01", require_poses=True).image_paths) == 4

  # A sequence folder the generator did not write (say, real KITTI) is never replaced.
  foreign = os.path.join(out, "sequences", "05", "image_2")
  os.makedirs(foreign)
  with pytest.raises(ValueError, match=r"sequences.05: exists and was not written by"):
    S.generate(out, ["05"], frames=3, workers=1, progress=False, overwrite=True,
               _image_size=(155, 47))
  assert os.path.isdir(foreign)


@pytest.mark.slow
def test_cli_with_two_workers(tmp_path):
  out = str(tmp_path / "root")
  env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  proc = subprocess.run([sys.executable, "-m", "data_prep.synthetic", "--out", out, "--sequences",
                         "03,10", "--frames", "3", "--workers", "2", "--image-size", "155x47",
                         "--no-progress"], capture_output=True, text=True, env=env, timeout=240)
  assert proc.returncode == 0, proc.stderr
  assert "frames/s" in proc.stdout and "generated ['03', '10']" in proc.stdout
  for name in ("03", "10"):
    seq = kl.load_sequence(out, name, require_poses=True, check_images=True)
    assert seq.image_size == (155, 47) and len(seq.image_paths) == 3
  bad = subprocess.run([sys.executable, "-m", "data_prep.synthetic", "--out", out, "--sequences",
                        "42"], capture_output=True, text=True, env=env, timeout=120)
  assert bad.returncode != 0 and "unknown synthetic sequence '42'" in bad.stderr


# ---------------------------------------------------------------------------------------------
# Styles: other looks of the same city (held-out worlds), same poses.

TINY = (155, 47)


def _read_root(root, name):
  """(images u8[N, H, W, 3], {file name: bytes} of poses, calib, times, params dict)."""
  seq = kl.load_sequence(root, name, require_poses=True, check_images=True)
  images = np.stack([kl.load_image_rgb(p) for p in seq.image_paths])
  files = {}
  for rel in (f"poses/{name}.txt", f"sequences/{name}/calib.txt", f"sequences/{name}/times.txt"):
    with open(os.path.join(root, rel), "rb") as f:
      files[rel] = f.read()
  with open(os.path.join(root, "sequences", name, "synthetic.json")) as f:
    params = json.load(f)
  return images, files, params


def test_styles_change_the_images_not_the_poses(tmp_path):
  roots = {}
  for label, kwargs in (("implicit", {}), ("default", {"style": "default"}),
                        ("suburb", {"style": "suburb"}), ("industrial", {"style": "industrial"})):
    roots[label] = str(tmp_path / label)
    S.generate(roots[label], ["06"], frames=3, workers=1, progress=False, _image_size=TINY,
               **kwargs)
  implicit, files, params = _read_root(roots["implicit"], "06")
  default, default_files, default_params = _read_root(roots["default"], "06")
  np.testing.assert_array_equal(default, implicit)  # the default look is the look without style
  assert default_files == files and default_params == params and params["style"] == "default"
  for style in ("suburb", "industrial"):
    images, style_files, style_params = _read_root(roots[style], "06")
    assert np.abs(images.astype(int) - implicit).mean() > 8, style  # another look
    assert style_files == files, style  # byte-identical poses, calib and times
    assert style_params == dict(params, style=style)  # only the recorded style differs


def test_style_presets_render_their_look(world):
  """Same pose in each style: the markings follow the style (industrial: solid yellow centre line;
  suburb: no centre or edge line) and the whole image changes."""
  assert sorted(S.STYLES) == ["default", "industrial", "suburb"]
  assert S.World(0).style == S.STYLES["default"] == S.Style()
  spot = _lane_spot(world)
  cam_to_city, _ = _camera(spot)
  K = S.camera_matrices()["P2"][:, :3]
  rgb = {s: S.Renderer(S.World(0, s), K, S.IMAGE_SIZE).render(cam_to_city) for s in S.STYLES}
  for z in (8.0, 14.0):  # ground rows (checked unobstructed) on the centre and the edge line
    v = int(round(CY + S.FY * H_CAM / z))
    z_row = H_CAM * S.FY / (v - CY)
    u_centre, u_edge = (int(round(CX + FX * lat / z_row)) for lat in (-S.LANE_OFFSET_M, 1.75))
    def spot_rgb(style, u):  # mean linear RGB of 5 pixels inside the 14-16 cm wide line
      image, aux = rgb[style]
      assert (aux["obj"][v, u - 2:u + 3] == -1).all(), style
      return image[v, u - 2:u + 3].mean(axis=0)

    r, g, b = spot_rgb("industrial", u_centre)
    assert r > b + 80 and g > b + 60, (z, r, g, b)  # solid yellow: no dash gaps
    assert spot_rgb("industrial", u_edge).mean() > 150
    assert spot_rgb("suburb", u_centre).mean() < 130 and spot_rgb("suburb", u_edge).mean() < 130
  # Another look everywhere, not only on the road.
  for style in ("suburb", "industrial"):
    assert np.abs(rgb[style][0] - rgb["default"][0]).mean() > 10, style


def test_unknown_style_is_a_clear_error(tmp_path, capsys):
  out = str(tmp_path / "root")
  with pytest.raises(ValueError, match=r"unknown synthetic style 'city'; known: \['default', "
                     r"'industrial', 'suburb'\]"):
    S.generate(out, ["00"], frames=2, workers=1, progress=False, style="city")
  assert not os.path.exists(out)  # nothing written
  with pytest.raises(ValueError, match="unknown synthetic style"):
    S.World(0, "city")
  with pytest.raises(SystemExit) as exc:
    S.main(["--out", out, "--style", "city"])
  assert exc.value.code == 2
  err = capsys.readouterr().err
  assert "--style" in err and "'city'" in err and "default" in err and "suburb" in err


def test_style_is_part_of_the_recorded_parameters(tmp_path):
  args = ("00", 3, 0, False, False, TINY)
  assert S._params(*args) == S._params(*args, "default")
  assert S._params(*args, "suburb") != S._params(*args, "industrial") != S._params(*args)
  out = str(tmp_path)
  S.generate(out, ["08"], frames=3, workers=1, progress=False, style="suburb", _image_size=TINY)
  again = S.generate(out, ["08"], frames=3, workers=1, progress=False, style="suburb",
                     _image_size=TINY)
  assert again["skipped"] == ["08"]
  # A folder of another style is not complete for this one.
  with pytest.raises(ValueError, match=r"already generated with .*'style': 'suburb'"):
    S.generate(out, ["08"], frames=3, workers=1, progress=False, _image_size=TINY)
  S.generate(out, ["08"], frames=3, workers=1, progress=False, overwrite=True, _image_size=TINY)

  # Folders written before styles existed record no style: they are the default look, complete.
  path = os.path.join(out, "sequences", "08", "synthetic.json")
  with open(path) as f:
    legacy = json.load(f)
  assert legacy.pop("style") == "default"
  with open(path, "w") as f:
    json.dump(legacy, f)
  assert S._is_complete(os.path.dirname(path), os.path.join(out, "poses", "08.txt"),
                        S._params("08", 3, 0, False, False, TINY)) is True
  skipped = S.generate(out, ["08"], frames=3, workers=1, progress=False, _image_size=TINY)
  assert skipped["skipped"] == ["08"] and skipped["frames_rendered"] == 0
  with pytest.raises(ValueError, match=r"already generated with .*'style': 'default'"):
    S.generate(out, ["08"], frames=3, workers=1, progress=False, style="industrial",
               _image_size=TINY)
