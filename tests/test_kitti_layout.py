"""KITTI odometry reader: parsing, validation errors, camera-2 offset and ego-frame conventions."""

import math
import os

import cv2
import numpy as np
import pytest

from data_prep import kitti_layout as kl

FX, CX, CY = 718.856, 607.1928, 185.2157


def _p_line(key, fx=FX, cx=CX, cy=CY, col=(0.0, 0.0, 0.0)):
  m = [fx, 0.0, cx, col[0], 0.0, fx, cy, col[1], 0.0, 0.0, 1.0, col[2]]
  return f"{key}: " + " ".join(f"{v:.12e}" for v in m)


def _pose_line(pose):
  return " ".join(f"{v:.12e}" for v in np.asarray(pose)[:3].reshape(-1))


def _png(width=8, height=6, value=0):
  img = np.full((height, width, 3), value, np.uint8)
  img[0, 0] = (255, 0, 0)  # BGR on disk: blue
  ok, data = cv2.imencode(".png", img)
  assert ok
  return data.tobytes()


def make_root(tmp_path, name="00", frames=3, *, p2_col=(44.857, 0.0, 0.0), poses=None,
              calib=None, times=None, with_poses=True, size=(8, 6)):
  """A tiny KITTI root; returns its path. `poses` f64[N, 4, 4] (default: 1 m steps along z)."""
  root = tmp_path / "kitti"
  seq = root / "sequences" / name
  (seq / "image_2").mkdir(parents=True)
  for i in range(frames):
    (seq / "image_2" / f"{i:06d}.png").write_bytes(_png(*size, value=10 * i))
  if calib is None:
    calib = "\n".join([_p_line("P0"), _p_line("P1", col=(-386.1448, 0, 0)), _p_line("P2", col=p2_col),
                       _p_line("P3", col=(-339.5, 2.2, 0.0027)),
                       "Tr: " + " ".join(["0.0"] * 12)]) + "\n"
  (seq / "calib.txt").write_text(calib)
  if times is None:
    times = "".join(f"{0.1 * i:.6e}\n" for i in range(frames))
  (seq / "times.txt").write_text(times)
  if with_poses:
    if poses is None:
      poses = np.stack([np.eye(4)] * frames)
      poses[:, 2, 3] = np.arange(frames)
    (root / "poses").mkdir(exist_ok=True)
    (root / "poses" / f"{name}.txt").write_text("".join(_pose_line(p) + "\n" for p in poses))
  return str(root)


def rot_y(angle):
  c, s = math.cos(angle), math.sin(angle)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# ---------------------------------------------------------------------------------------------
# Reading a valid root.


def test_load_sequence_reads_every_field(tmp_path):
  root = make_root(tmp_path, frames=3, size=(8, 6))
  seq = kl.load_sequence(root, "00", require_poses=True, check_images=True)
  assert seq.name == "00" and seq.root == root
  assert [os.path.basename(p) for p in seq.image_paths] == ["000000.png", "000001.png", "000002.png"]
  assert seq.image_size == (8, 6)
  np.testing.assert_allclose(seq.K, [[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
  assert seq.P2.shape == (3, 4) and seq.P2[0, 3] == pytest.approx(44.857)
  np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2])
  assert seq.cam0_poses.shape == (3, 4, 4) and seq.cam0_poses.dtype == np.float64
  np.testing.assert_allclose(seq.cam0_poses[2, :3, 3], [0, 0, 2])
  np.testing.assert_array_equal(seq.cam_to_ego, [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
  img = kl.load_image_rgb(seq.image_paths[0])
  assert img.shape == (6, 8, 3) and img.dtype == np.uint8
  assert tuple(img[0, 0]) == (0, 0, 255)  # BGR (255, 0, 0) on disk -> RGB blue


def test_list_sequences_skips_hidden_and_imageless(tmp_path):
  root = make_root(tmp_path, "03")
  os.makedirs(os.path.join(root, "sequences", ".04.partial", "image_2"))
  os.makedirs(os.path.join(root, "sequences", "05", "velodyne"))
  make_root(tmp_path / "b", "01")
  os.rename(os.path.join(tmp_path / "b", "kitti", "sequences", "01"), os.path.join(root, "sequences", "01"))
  assert kl.list_sequences(root) == ["01", "03"]


def test_read_calib_keeps_other_fields(tmp_path):
  path = tmp_path / "calib.txt"
  path.write_text(_p_line("P2") + "\nR0_rect: 1 0 0 0 1 0 0 0 1\n\n")
  calib = kl.read_calib(str(path))
  assert calib["P2"].shape == (3, 4) and calib["R0_rect"].shape == (9,)


def test_poses_absent_is_none_unless_required(tmp_path):
  root = make_root(tmp_path, "11", with_poses=False)
  seq = kl.load_sequence(root, "11")
  assert seq.cam0_poses is None
  with pytest.raises(kl.KittiFormatError, match=r"poses.11\.txt.*no ground-truth poses"):
    seq.ego_poses()
  with pytest.raises(kl.KittiFormatError, match=r"poses.11\.txt: missing pose file"):
    kl.load_sequence(root, "11", require_poses=True)


# ---------------------------------------------------------------------------------------------
# Conventions worked by hand.


def test_cam2_offset_by_hand(tmp_path):
  # P2 = K [I | t2] with only fx * b in the last column: t2 = (44.857 / 718.856, 0, 0).
  seq = kl.load_sequence(make_root(tmp_path, p2_col=(44.857, 0.0, 0.0)), "00")
  np.testing.assert_allclose(seq.cam2_offset, [0.0624, 0.0, 0.0], atol=1e-4)
  # The real KITTI column (seqs 04-12 values): x = (P03 - cx P23) / fx, y = (P13 - cy P23) / fy.
  seq = kl.load_sequence(make_root(tmp_path / "b", p2_col=(44.857, 0.2163, 0.002745)), "00")
  expected = [(44.857 - CX * 0.002745) / FX, (0.2163 - CY * 0.002745) / FX, 0.002745]
  np.testing.assert_allclose(seq.cam2_offset, expected, rtol=1e-12)
  assert expected[0] == pytest.approx(0.06008, abs=1e-5)


def test_ego_pose_forward_and_left_turn_by_hand(tmp_path):
  # Camera 0 moves 1 m along z_cam (forward) and turns left by 10 degrees. Turning left rotates
  # the optical axis towards -x_cam, i.e. by -10 degrees about y_cam (which points down).
  theta = math.radians(10.0)
  poses = np.stack([np.eye(4)] * 2)
  poses[1, :3, :3] = rot_y(-theta)
  poses[1, :3, 3] = [0.0, 0.0, 1.0]
  assert (poses[1, :3, :3] @ [0, 0, 1])[0] < 0  # the axis swings to the left (x right)

  seq = kl.load_sequence(make_root(tmp_path, frames=2, poses=poses, p2_col=(0.0, 0.0, 0.0)), "00")
  ego = seq.ego_poses_3dof()
  np.testing.assert_allclose(ego[0], [0.0, 0.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(ego[1], [1.0, 0.0, theta], atol=1e-12)  # x forward, yaw CCW > 0
  e6 = seq.ego_poses()
  np.testing.assert_allclose(e6[1, :3, 3], [1.0, 0.0, 0.0], atol=1e-12)
  # Relative target T_{1<-0}: the origin of frame 0 lies 1 m behind, rotated by -theta.
  rel = kl.relative_3dof(ego[0], ego[1])
  np.testing.assert_allclose(rel, [-math.cos(theta), math.sin(theta), -theta], atol=1e-12)

  # With the camera-2 baseline b: cam2 centres (in cam0-world) are (-b, 0, 0) and
  # (-b cos(theta), 0, 1 - b sin(theta)); ego = (z, -x, -y) of those.
  b = 44.857 / FX
  seq = kl.load_sequence(make_root(tmp_path / "b", frames=2, poses=poses), "00")
  e6 = seq.ego_poses()
  np.testing.assert_allclose(e6[0, :3, 3], [0.0, b, 0.0], atol=1e-12)
  np.testing.assert_allclose(e6[1, :3, 3], [1 - b * math.sin(theta), b * math.cos(theta), 0.0],
                             atol=1e-12)
  np.testing.assert_allclose(seq.ego_poses_3dof()[:, 2], [0.0, theta], atol=1e-12)


def _se2(x, y, yaw):
  return np.array([[math.cos(yaw), -math.sin(yaw), x], [math.sin(yaw), math.cos(yaw), y], [0, 0, 1]])


def test_relative_3dof_matches_independent_se2_product():
  rng = np.random.default_rng(0)
  p_t = np.column_stack([rng.uniform(-50, 50, (64, 2)), rng.uniform(-np.pi, np.pi, 64)])
  p_t1 = p_t + np.column_stack([rng.uniform(-3, 3, (64, 2)), rng.uniform(-0.8, 0.8, 64)])
  got = kl.relative_3dof(p_t, p_t1)
  for k in range(64):
    m = np.linalg.inv(_se2(*p_t1[k])) @ _se2(*p_t[k])
    want = [m[0, 2], m[1, 2], math.atan2(m[1, 0], m[0, 0])]
    np.testing.assert_allclose(got[k], want, atol=1e-10)
  # The 6-DoF form agrees for planar poses and gives back the same numbers.
  rel6 = kl.relative_6dof(kl.pose_from_planar(p_t), kl.pose_from_planar(p_t1))
  np.testing.assert_allclose(kl.planar_from_pose(rel6), got, atol=1e-10)


def test_relative_3dof_wraps_yaw():
  rel = kl.relative_3dof([0, 0, math.radians(179)], [0, 0, math.radians(-179)])
  assert rel[2] == pytest.approx(math.radians(-2))


# ---------------------------------------------------------------------------------------------
# Validation: each malformed input names the file and what was expected.


def test_missing_sequences_folder(tmp_path):
  with pytest.raises(kl.KittiFormatError, match=r"sequences: missing folder"):
    kl.list_sequences(str(tmp_path))
  with pytest.raises(kl.KittiFormatError, match=r"sequences: missing folder"):
    kl.load_sequence(str(tmp_path), "00")


def test_missing_calib(tmp_path):
  root = make_root(tmp_path)
  os.remove(os.path.join(root, "sequences", "00", "calib.txt"))
  with pytest.raises(kl.KittiFormatError, match=r"calib\.txt: missing calibration file"):
    kl.load_sequence(root, "00")


@pytest.mark.parametrize("calib, pattern", [
    (_p_line("P0") + "\n" + _p_line("P1") + "\n", r"calib\.txt: missing field 'P2:'"),
    ("P2: 1 2 3 4 5 6 7 8 9 10 11\n", r"calib\.txt:1: field P2: expected 12 numbers, got 11"),
    (_p_line("P0") + "\nP2: 1 0 0 0 0 1 0 0 0 0 1 x\n", r"calib\.txt:2: field P2: expected numbers"),
    (_p_line("P2") + "\n" + _p_line("P2") + "\n", r"calib\.txt:2: field P2 appears twice"),
    ("P2 718 0 607 0 0 718 185 0 0 0 1 0\n", r"calib\.txt:1: expected 'KEY: numbers'"),
    ("P2: 718 0 607 0 0 718 185 0 0 0 0 0\n", r"calib\.txt: field P2: .* is not a pinhole K"),
])
def test_bad_calib(tmp_path, calib, pattern):
  root = make_root(tmp_path, calib=calib)
  with pytest.raises(kl.KittiFormatError, match=pattern):
    kl.load_sequence(root, "00")


def test_bad_pose_lines_name_the_line(tmp_path):
  poses = np.stack([np.eye(4)] * 3)
  root = make_root(tmp_path, poses=poses)
  path = os.path.join(root, "poses", "00.txt")
  lines = open(path).read().splitlines()
  open(path, "w").write("\n".join(lines[:2] + [" ".join(lines[2].split()[:11])]) + "\n")
  with pytest.raises(kl.KittiFormatError, match=r"00\.txt:3: pose 2: expected 12 numbers, got 11"):
    kl.load_sequence(root, "00")
  for bad in ("nan", "inf", "-inf"):
    fields = lines[1].split()
    fields[3] = bad
    open(path, "w").write("\n".join([lines[0], " ".join(fields), lines[2]]) + "\n")
    with pytest.raises(kl.KittiFormatError, match=r"00\.txt:2: pose 1: NaN or inf"):
      kl.read_poses(path)
  fields = lines[0].split()
  fields[0] = "2.0"  # scaled rotation block
  open(path, "w").write("\n".join([" ".join(fields)] + lines[1:]) + "\n")
  with pytest.raises(kl.KittiFormatError, match=r"00\.txt:1: pose 0: rotation block is not a rotation"):
    kl.read_poses(path)
  open(path, "w").write("\n".join([lines[0], "", lines[1], lines[2]]) + "\n")
  with pytest.raises(kl.KittiFormatError, match=r"00\.txt:2: blank line"):
    kl.read_poses(path)


@pytest.mark.parametrize("num_poses", [2, 4])
def test_pose_count_must_match_images(tmp_path, num_poses):
  poses = np.stack([np.eye(4)] * num_poses)
  root = make_root(tmp_path, frames=3, poses=poses)
  with pytest.raises(kl.KittiFormatError, match=rf"00\.txt: {num_poses} poses for 3 images"):
    kl.load_sequence(root, "00")


def test_times_must_match_images_and_increase(tmp_path):
  root = make_root(tmp_path, frames=3, times="0.0\n0.1\n")
  with pytest.raises(kl.KittiFormatError, match=r"times\.txt: 2 timestamps for 3 images"):
    kl.load_sequence(root, "00")
  root = make_root(tmp_path / "b", frames=3, times="0.0\n0.2\n0.1\n")
  with pytest.raises(kl.KittiFormatError, match=r"times\.txt:3: time 2 = 0.1 is not after"):
    kl.load_sequence(root, "00")
  os.remove(os.path.join(root, "sequences", "00", "times.txt"))
  with pytest.raises(kl.KittiFormatError, match=r"times\.txt: missing timestamp file"):
    kl.load_sequence(root, "00")


def test_empty_sequence_and_bad_names(tmp_path):
  root = make_root(tmp_path, frames=2)
  image_dir = os.path.join(root, "sequences", "00", "image_2")
  os.rename(os.path.join(image_dir, "000001.png"), os.path.join(image_dir, "000002.png"))
  with pytest.raises(kl.KittiFormatError, match=r"000002\.png: expected frame 000001\.png"):
    kl.load_sequence(root, "00")
  for f in os.listdir(image_dir):
    os.remove(os.path.join(image_dir, f))
  with pytest.raises(kl.KittiFormatError, match=r"image_2: empty sequence"):
    kl.load_sequence(root, "00")
  os.rmdir(image_dir)
  with pytest.raises(kl.KittiFormatError, match=r"image_2: missing folder"):
    kl.load_sequence(root, "00")
  with pytest.raises(kl.KittiFormatError, match=r"sequences.07: missing sequence folder"):
    kl.load_sequence(root, "07")


def test_truncated_and_unreadable_png(tmp_path):
  root = make_root(tmp_path, frames=3, size=(64, 48))
  image_dir = os.path.join(root, "sequences", "00", "image_2")
  path = os.path.join(image_dir, "000001.png")
  data = open(path, "rb").read()
  open(path, "wb").write(data[: len(data) // 2])
  with pytest.raises(kl.KittiFormatError, match=r"000001\.png: truncated PNG"):
    kl.load_image_rgb(path)
  kl.load_sequence(root, "00")  # headers only: the cut-off file is found on decode
  with pytest.raises(kl.KittiFormatError, match=r"000001\.png: truncated PNG"):
    kl.load_sequence(root, "00", check_images=True)
  open(path, "wb").write(b"not an image at all")
  with pytest.raises(kl.KittiFormatError, match=r"000001\.png: cannot decode image"):
    kl.load_image_rgb(path)
  open(path, "wb").write(b"")
  with pytest.raises(kl.KittiFormatError, match=r"000001\.png: cannot decode image"):
    kl.load_image_rgb(path)
  with pytest.raises(kl.KittiFormatError, match=r"000009\.png: cannot read image"):
    kl.load_image_rgb(os.path.join(image_dir, "000009.png"))
  # First image unreadable: its header is needed for image_size.
  open(os.path.join(image_dir, "000000.png"), "wb").write(b"GIF89a")
  with pytest.raises(kl.KittiFormatError, match=r"000000\.png: not a PNG file"):
    kl.load_sequence(root, "00")


def test_check_images_catches_size_change(tmp_path):
  root = make_root(tmp_path, frames=2, size=(8, 6))
  path = os.path.join(root, "sequences", "00", "image_2", "000001.png")
  open(path, "wb").write(_png(10, 6))
  kl.load_sequence(root, "00")
  with pytest.raises(kl.KittiFormatError, match=r"000001\.png: image is 10x6, expected 8x6"):
    kl.load_sequence(root, "00", check_images=True)
