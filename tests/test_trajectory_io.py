"""KITTI / TUM trajectory files and ego <-> camera-0 conversions."""

import math

import numpy as np
import pytest

from bevodom_jax.eval import trajectory_io as tio

# DESIGN.md cam_to_ego; a KITTI-like t2 (P2 of seq 04-12: 46.9 / 707 m left, small y/z).
CAM_TO_EGO = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])
T2 = np.array([0.0597, -0.0003, 0.0038])


def _random_rotation(rng):
  q = rng.normal(size=4)
  q /= np.linalg.norm(q)
  w, x, y, z = q
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _random_poses(rng, n=30, spread=300.0):
  poses = np.tile(np.eye(4), (n, 1, 1))
  for i in range(n):
    poses[i, :3, :3] = _random_rotation(rng)
    poses[i, :3, 3] = rng.normal(scale=spread, size=3)
  return poses


def _camera_drive(rng, n=40):
  """KITTI-like camera-0 poses: forward along z, yaw about -y (camera y is down), P0_0 = I."""
  poses = [np.eye(4)]
  for _ in range(n - 1):
    yaw = rng.normal(scale=0.03)
    step = np.eye(4)
    step[:3, :3] = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                             [-math.sin(yaw), 0, math.cos(yaw)]])
    step[:3, 3] = [rng.normal(scale=0.05), rng.normal(scale=0.01), 1.5]
    poses.append(poses[-1] @ step)
  return np.stack(poses)


def test_kitti_round_trip_and_format(tmp_path):
  rng = np.random.default_rng(0)
  poses = _random_poses(rng)
  path = tmp_path / "seq.txt"
  tio.write_kitti(path, poses)
  lines = path.read_text().splitlines()
  assert len(lines) == poses.shape[0]
  assert all(len(line.split()) == 12 for line in lines)
  np.testing.assert_allclose(float(lines[3].split()[7]), poses[3, 1, 3], rtol=1e-9)  # row-major
  back = tio.read_kitti(path)
  np.testing.assert_allclose(back, poses, rtol=1e-9, atol=1e-12)
  np.testing.assert_array_equal(back[:, 3], np.tile([0, 0, 0, 1.0], (poses.shape[0], 1)))
  assert [p.name for p in tmp_path.iterdir()] == ["seq.txt"]  # the temp file was renamed


def test_tum_round_trip_and_quaternions(tmp_path):
  rng = np.random.default_rng(1)
  poses = _random_poses(rng, n=40)
  # near-180 degree rotations exercise every Shepperd branch
  for i, axis in enumerate(np.eye(3)):
    angle = math.pi - 1e-3
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    poses[i, :3, :3] = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
  times = 0.1 * np.arange(poses.shape[0]) + 1.5e9
  path = tmp_path / "seq.tum"
  tio.write_tum(path, times, poses)
  first = path.read_text().splitlines()[0].split()
  assert len(first) == 8
  q = np.array([float(v) for v in first[4:]])
  np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-9)
  assert q[3] >= 0
  t_back, p_back = tio.read_tum(path)
  np.testing.assert_allclose(t_back, times, rtol=0, atol=1e-6)
  np.testing.assert_allclose(p_back, poses, rtol=1e-8, atol=1e-8)


def test_evo_reads_our_files_unchanged(tmp_path):
  file_interface = pytest.importorskip("evo.tools.file_interface")
  rng = np.random.default_rng(2)
  poses = _random_poses(rng, n=25)
  tio.write_kitti(tmp_path / "a.txt", poses)
  evo_kitti = file_interface.read_kitti_poses_file(str(tmp_path / "a.txt"))
  np.testing.assert_allclose(np.stack(evo_kitti.poses_se3), poses, rtol=1e-9, atol=1e-12)
  times = np.arange(25) * 0.1
  tio.write_tum(tmp_path / "a.tum", times, poses)
  evo_tum = file_interface.read_tum_trajectory_file(str(tmp_path / "a.tum"))
  np.testing.assert_allclose(evo_tum.timestamps, times, atol=1e-9)
  np.testing.assert_allclose(np.stack(evo_tum.poses_se3), poses, rtol=1e-8, atol=1e-8)
  # and we read what evo writes
  file_interface.write_kitti_poses_file(str(tmp_path / "evo.txt"), evo_kitti)
  np.testing.assert_allclose(tio.read_kitti(tmp_path / "evo.txt"), poses, rtol=1e-6, atol=1e-9)


def test_bad_files_name_file_and_line(tmp_path):
  path = tmp_path / "bad.txt"
  good = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])
  path.write_text(f"{good}\n{good}\n1 2 3\n")
  with pytest.raises(ValueError, match=r"bad\.txt:3: expected 12 numbers"):
    tio.read_kitti(path)
  path.write_text(f"{good}\n{good.replace('0', 'x', 1)}\n")
  with pytest.raises(ValueError, match=r"bad\.txt:2: not a number"):
    tio.read_kitti(path)
  path.write_text("\n")
  with pytest.raises(ValueError, match="no poses"):
    tio.read_kitti(path)
  path.write_text("# comment\n0.0 1 2 3 0 0 0\n")
  with pytest.raises(ValueError, match=r"bad\.txt:2: expected 8 numbers"):
    tio.read_tum(path)
  with pytest.raises(ValueError, match="not a rotation"):
    tio.write_tum(tmp_path / "x.tum", [0.0], np.diag([2.0, 1.0, 1.0, 1.0])[None])
  with pytest.raises(ValueError, match="timestamps"):
    tio.write_tum(tmp_path / "x.tum", [0.0, 1.0], np.eye(4)[None])
  with pytest.raises(ValueError, match=r"f64\[N, 4, 4\]"):
    tio.write_kitti(tmp_path / "x.txt", np.eye(4))
  assert not (tmp_path / "x.tum").exists() and not (tmp_path / "x.txt").exists()


def test_ego_to_cam0_recovers_poses_file():
  rng = np.random.default_rng(3)
  cam0 = _camera_drive(rng)
  ego = tio.cam0_to_ego_trajectory(cam0, CAM_TO_EGO, T2)
  # Ego axes: the drive goes along +x (forward), the height stays ~0.
  assert ego[-1, 0, 3] > 50 and abs(ego[-1, 2, 3]) < 2.0
  # The ego origin is the cam2 centre: cam0 centre + R0 t2 ... expressed in ego axes.
  centre_cam2 = cam0[5, :3, :3] @ (-T2) + cam0[5, :3, 3]
  np.testing.assert_allclose(ego[5, :3, 3], CAM_TO_EGO[:3, :3] @ centre_cam2, atol=1e-12)
  np.testing.assert_allclose(tio.ego_to_cam0_trajectory(ego, CAM_TO_EGO, T2), cam0, atol=1e-10)
  # Any world frame for the ego poses (e.g. a chained estimate starting at identity).
  world = np.eye(4)
  world[:3, :3] = _random_rotation(rng)
  world[:3, 3] = [10.0, -4.0, 2.0]
  np.testing.assert_allclose(tio.ego_to_cam0_trajectory(world @ ego, CAM_TO_EGO, T2), cam0,
                             atol=1e-9)
  # A sub-sequence is expressed relative to its first frame.
  np.testing.assert_allclose(tio.ego_to_cam0_trajectory(ego[7:], CAM_TO_EGO, T2),
                             np.linalg.inv(cam0[7]) @ cam0[7:], atol=1e-10)
  # Ignoring t2 gives different (wrong) poses: the offset matters.
  assert np.abs(tio.ego_to_cam0_trajectory(ego, CAM_TO_EGO, np.zeros(3)) - cam0).max() > 1e-3
  with pytest.raises(ValueError, match="cam2_offset"):
    tio.ego_to_cam0_trajectory(ego, CAM_TO_EGO, [0.0, 0.0])
