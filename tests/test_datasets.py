"""NCLT and Oxford RobotCar: the synthetic layouts, the readers, the conversion, the runs.

One rendered drive (sequences 00 and 10, `_FRAMES` frames at `_SIZE`) is written in the NCLT
layout by ``python -m data_prep.synthetic --layout nclt`` and, from the same render, in the Oxford
layout; the readers must give back the KITTI-layout writer's frames and relative motions.
"""

import json
import os
import shutil
import subprocess
import sys
import types

import cv2
import numpy as np
import pytest

from bevodom_jax import poses
from data_prep import converted
from data_prep import kitti_layout
from data_prep import nclt
from data_prep import oxford
from data_prep.world import layout_datasets

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_FRAMES = 24
_SIZE = "320x96"
NCLT_TRAIN, NCLT_TEST = "2012-01-08", "2012-03-17"
OX_TRAIN, OX_TEST = "2019-01-11-13-24-51", "2019-01-15-13-06-37"


def _env():
  env = dict(os.environ, PYTHONPATH=REPO)
  env.pop("XLA_FLAGS", None)  # a fresh process: one device, like a user's first run
  return env


def _synthetic(layout, out):
  cmd = [sys.executable, "-m", "data_prep.synthetic", "--layout", layout, "--out", str(out),
         "--sequences", "00,10", "--frames", str(_FRAMES), "--image-size", _SIZE, "--workers", "2",
         "--no-progress"]
  res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=1200)
  assert res.returncode == 0, res.stderr[-4000:]
  return str(out)


@pytest.fixture(scope="session")
def nclt_root(tmp_path_factory):
  return _synthetic("nclt", tmp_path_factory.mktemp("nclt") / "root")


@pytest.fixture(scope="session")
def oxford_root(tmp_path_factory, nclt_root):
  out = tmp_path_factory.mktemp("oxford") / "root"
  # The same render: the generator finds it complete and only writes the Oxford files.
  shutil.copytree(os.path.join(nclt_root, layout_datasets.KITTI_SUBDIR),
                  out / layout_datasets.KITTI_SUBDIR)
  return _synthetic("oxford", out)


def _kitti(root, seq="00"):
  return kitti_layout.load_sequence(os.path.join(root, layout_datasets.KITTI_SUBDIR), seq,
                                    require_poses=True)


# ---------------------------------------------------------------------------------------------
# Layouts on disk.


def test_synthetic_nclt_layout_is_the_dataset_layout(nclt_root):
  for session in (NCLT_TRAIN, NCLT_TEST):
    images = sorted(os.listdir(os.path.join(nclt_root, session, "lb3", "Cam5")))
    assert len(images) == _FRAMES and all(n.endswith(".tiff") and n[:-5].isdigit() for n in images)
    raw = cv2.imread(os.path.join(nclt_root, session, "lb3", "Cam5", images[0]))
    assert raw.shape == (320, 96, 3)  # stored rotated (sideways camera)
    rows = open(os.path.join(nclt_root, "ground_truth", f"groundtruth_{session}.csv")).read()
    assert len(rows.splitlines()) == 2 * _FRAMES - 1  # frame times + half-way: interpolated
    assert len(rows.splitlines()[0].split(",")) == 7
  for name in ("K_cam5.csv", "x_lb3_c5.csv", "U2D_Cam5_96X320.txt"):
    assert os.path.getsize(os.path.join(nclt_root, "cam_params", name)) > 0


def test_synthetic_oxford_layout_is_the_dataset_layout(oxford_root):
  base = os.path.join(oxford_root, OX_TRAIN)
  stamps = [l.split() for l in open(os.path.join(base, "mono_rear.timestamps"))]
  assert len(stamps) == _FRAMES and all(len(s) == 2 for s in stamps)
  raw = cv2.imread(os.path.join(base, "mono_rear", f"{stamps[0][0]}.png"), cv2.IMREAD_UNCHANGED)
  assert raw.shape == (96, 320) and raw.dtype == np.uint8  # Bayer mosaic
  header = open(os.path.join(base, "gps", "ins.csv")).readline().strip().split(",")
  assert {"timestamp", "northing", "easting", "down", "roll", "pitch", "yaw"} <= set(header)
  lut = np.fromfile(os.path.join(oxford_root, "models", "mono_rear_distortion_lut.bin"))
  assert lut.size == 2 * 320 * 96


# ---------------------------------------------------------------------------------------------
# Readers against the KITTI-layout writer (same render).


def _relative_ego(seq):
  return poses.relative_from_absolute(seq.ego_poses())


def test_nclt_frames_and_motions_equal_the_kitti_layout(nclt_root, tmp_path):
  for session, seq in ((NCLT_TRAIN, "00"), (NCLT_TEST, "10")):
    ref = _kitti(nclt_root, seq)
    s = nclt.load_session(nclt_root, session)
    assert s.image_size == ref.image_size and s.num_frames == ref.num_frames
    np.testing.assert_allclose(s.K, ref.K, atol=1e-6)
    for i in (0, _FRAMES // 2, _FRAMES - 1):  # undistort (identity map) + rotate: exact
      np.testing.assert_array_equal(s.load(i), kitti_layout.load_image_rgb(ref.image_paths[i]))
    staged = str(tmp_path / "staged")
    assert converted.stage(staged, [s], progress=False) == {s.name: "converted"}
    got = kitti_layout.load_sequence(staged, s.name, require_poses=True)
    np.testing.assert_allclose(_relative_ego(got), _relative_ego(ref), atol=1e-7)
    np.testing.assert_array_equal(kitti_layout.load_image_rgb(got.image_paths[3]),
                                  kitti_layout.load_image_rgb(ref.image_paths[3]))
    np.testing.assert_allclose(np.diff(got.times), np.diff(ref.times), atol=1e-6)
    # Unchanged sources: reused, not rewritten.
    assert converted.stage(staged, [nclt.load_session(nclt_root, session)],
                           progress=False) == {s.name: "reused"}


def test_oxford_frames_and_motions_equal_the_kitti_layout(oxford_root, tmp_path):
  ref = _kitti(oxford_root, "00")
  s = oxford.load_session(oxford_root, OX_TRAIN)
  assert s.image_size == ref.image_size and s.num_frames == ref.num_frames
  np.testing.assert_allclose(s.K, ref.K, atol=1e-5)
  for i in (0, _FRAMES - 1):
    got = s.load(i).astype(float)
    want = kitti_layout.load_image_rgb(ref.image_paths[i]).astype(float)
    # Bilinear demosaicing of a full-colour render is lossy (texture edges), not a colour swap:
    assert np.abs(got - want).mean() < 10
    np.testing.assert_allclose(got.mean(axis=(0, 1)), want.mean(axis=(0, 1)), atol=3)
  staged = str(tmp_path / "staged")
  converted.stage(staged, [s], progress=False)
  got = kitti_layout.load_sequence(staged, s.name, require_poses=True)
  # INS text has micrometre northing/easting at ~5.7e6 m: relative motions agree to ~1e-6.
  np.testing.assert_allclose(_relative_ego(got), _relative_ego(ref), atol=2e-5)


# ---------------------------------------------------------------------------------------------
# Formats and frame algebra.


def test_rggb_demosaic_keeps_the_colour_order():
  rgb = np.zeros((8, 10, 3), np.uint8)
  rgb[:] = (200, 90, 30)
  out = oxford.demosaic(layout_datasets.mosaic_rggb(rgb))
  np.testing.assert_array_equal(out[2:-2, 2:-2], rgb[2:-2, 2:-2])


def test_u2d_map_is_applied_as_the_devkit_does(tmp_path):
  w, h = 6, 4
  path = tmp_path / "U2D_Cam5_6X4.txt"
  # Undistorted pixel (r, c) samples raw pixel (r, c + 1): "row col v u" lines.
  lines = [f"width/cols = {w} , height/rows = {h}"]
  lines += [f"{r} {c} {r} {min(c + 1, w - 1)}" for r in range(h) for c in range(w)]
  path.write_text("\n".join(lines) + "\n")
  maps = nclt.read_u2d(str(path))
  raw = np.arange(h * w * 3, dtype=np.uint8).reshape(h, w, 3)
  up = nclt.process_frame(raw, maps, None)
  want = cv2.rotate(np.concatenate([raw[:, 1:], raw[:, -1:]], axis=1), cv2.ROTATE_90_CLOCKWISE)
  np.testing.assert_array_equal(up, want)
  path.write_text("\n".join(lines[:-1]) + "\n")
  with pytest.raises(nclt.NcltFormatError, match="U2D_Cam5_6X4.txt"):
    nclt.read_u2d(str(path))


@pytest.mark.parametrize("crop", [None, (3, 5, 40, 30)])
def test_nclt_rotation_and_crop_keep_k_consistent(crop):
  raw_size = (60, 50)  # W, H of the unrotated image
  K_raw = np.array([[80.0, 0, 31.0], [0, 82.0, 24.0], [0, 0, 1]])
  K_up = nclt.upright_K(K_raw, raw_size, crop)
  X_up = np.array([0.3, -0.2, 4.0, 1.0])  # a point in the upright camera frame
  X_raw = np.linalg.inv(nclt.UP_FROM_RAW) @ X_up
  u, v, _ = (K_raw @ X_raw[:3]) / X_raw[2]
  x0, y0, _, h = crop or (0, 0, raw_size[0], raw_size[1])
  u, v = u - x0, v - y0
  up = (K_up @ X_up[:3]) / X_up[2]
  np.testing.assert_allclose(up[:2], (h - 1 - v, u), atol=1e-9)  # ROTATE_90_CLOCKWISE


def test_ned_conversion_and_euler_round_trip():
  T = converted.pose_from_xyzrpy([1.0, -2.0, 3.0, 0.1, -0.2, 2.5])
  np.testing.assert_allclose(converted.pose_from_xyzrpy(converted.xyzrpy_from_pose(T)), T,
                             atol=1e-12)
  np.testing.assert_allclose(converted.flu_to_ned(converted.flu_to_ned(T)), T, atol=1e-15)
  # A left turn (yaw > 0 with z up) is a negative yaw with z down; forward stays forward.
  left = converted.pose_from_xyzrpy([1.0, 0.5, 0.0, 0.0, 0.0, 0.2])
  v = converted.xyzrpy_from_pose(converted.flu_to_ned(left))
  np.testing.assert_allclose(v, [1.0, -0.5, 0.0, 0.0, 0.0, -0.2], atol=1e-12)
  # NCLT devkit ssc_to_homo order: Rz(h) Ry(p) Rx(r).
  r, p, h = 0.3, -0.4, 1.2
  Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
  Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
  Rz = np.array([[np.cos(h), -np.sin(h), 0], [np.sin(h), np.cos(h), 0], [0, 0, 1]])
  np.testing.assert_allclose(nclt.pose_from_ssc([0, 0, 0, r, p, h], degrees=False)[:3, :3],
                             Rz @ Ry @ Rx, atol=1e-12)


def test_interpolation_is_linear_and_slerped():
  t = np.array([0.0, 1.0])
  P = converted.pose_from_xyzrpy(np.array([[0, 0, 0, 0, 0, 0], [2.0, 4.0, 0, 0, 0, 0.4]]))
  mid = converted.interpolate_poses(t, P, np.array([0.25]))[0]
  np.testing.assert_allclose(converted.xyzrpy_from_pose(mid), [0.5, 1.0, 0, 0, 0, 0.1],
                             atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Bad inputs: clear errors naming the file (and line).


def _copy(src, dst):
  shutil.copytree(src, dst, ignore=shutil.ignore_patterns(layout_datasets.KITTI_SUBDIR))
  return str(dst)


def test_nclt_bad_inputs_name_the_file(nclt_root, tmp_path):
  root = _copy(nclt_root, tmp_path / "nclt")
  gt = os.path.join(root, "ground_truth", f"groundtruth_{NCLT_TRAIN}.csv")
  lines = open(gt).read().splitlines()
  # Timestamps out of order.
  bad = lines[:4] + [lines[5], lines[4]] + lines[6:]
  open(gt, "w").write("\n".join(bad) + "\n")
  with pytest.raises(nclt.NcltFormatError, match=rf"groundtruth_{NCLT_TRAIN}\.csv:6: .*not after"):
    nclt.load_session(root, NCLT_TRAIN)
  # A malformed row.
  open(gt, "w").write("\n".join(lines[:2] + ["1,2,3"] + lines[3:]) + "\n")
  with pytest.raises(nclt.NcltFormatError, match=rf"groundtruth_{NCLT_TRAIN}\.csv:3: .*7 numbers"):
    nclt.load_session(root, NCLT_TRAIN)
  # An image without a pose (after the end of the ground truth).
  open(gt, "w").write("\n".join(lines) + "\n")
  cam = os.path.join(root, NCLT_TRAIN, "lb3", "Cam5")
  last = sorted(os.listdir(cam))[-1]
  late = os.path.join(cam, f"{int(last[:-5]) + 10_000_000}.tiff")
  shutil.copy(os.path.join(cam, last), late)
  with pytest.raises(nclt.NcltFormatError,
                     match=rf"{os.path.basename(late)}: image without a pose"):
    nclt.load_session(root, NCLT_TRAIN)
  os.remove(late)
  # Missing ground truth.
  os.remove(gt)
  with pytest.raises(nclt.NcltFormatError, match=rf"groundtruth_{NCLT_TRAIN}\.csv: missing"):
    nclt.load_session(root, NCLT_TRAIN)
  # The run reports it as a usage error (exit code 2 in the CLI), naming the file.
  from experiments import kitti as runner
  from experiments import nclt as nclt_cli
  from experiments.configs import nclt as presets
  convert = nclt_cli.make_convert("nclt", nclt, "--nclt-root", "nclt")
  args = types.SimpleNamespace(dataset_root=root, cache_dir=str(tmp_path / "cache"))
  with pytest.raises(runner.UsageError, match=rf"groundtruth_{NCLT_TRAIN}\.csv"):
    convert(presets.get_config("smoke"), args, False)


def test_oxford_bad_inputs_name_the_file(oxford_root, tmp_path):
  root = _copy(oxford_root, tmp_path / "oxford")
  base = os.path.join(root, OX_TRAIN)
  ts = os.path.join(base, "mono_rear.timestamps")
  lines = open(ts).read().splitlines()
  open(ts, "w").write("\n".join(lines[:2] + [lines[3], lines[2]] + lines[4:]) + "\n")
  with pytest.raises(oxford.OxfordFormatError, match=r"mono_rear\.timestamps:4: .*not after"):
    oxford.load_session(root, OX_TRAIN)
  # An image without a pose: listed after the last INS row.
  late = int(lines[-1].split()[0]) + 10_000_000
  shutil.copy(os.path.join(base, "mono_rear", lines[-1].split()[0] + ".png"),
              os.path.join(base, "mono_rear", f"{late}.png"))
  open(ts, "w").write("\n".join(lines + [f"{late} 1"]) + "\n")
  with pytest.raises(oxford.OxfordFormatError, match=rf"{late}\.png: image without a pose"):
    oxford.load_session(root, OX_TRAIN)
  # A listed image that is missing.
  os.remove(os.path.join(base, "mono_rear", f"{late}.png"))
  with pytest.raises(oxford.OxfordFormatError, match=rf"{late}\.png: missing image listed at "
                     r".*mono_rear\.timestamps:"):
    oxford.load_session(root, OX_TRAIN)
  open(ts, "w").write("\n".join(lines) + "\n")
  # INS out of order, then missing.
  ins = os.path.join(base, "gps", "ins.csv")
  rows = open(ins).read().splitlines()
  open(ins, "w").write("\n".join(rows[:3] + [rows[4], rows[3]] + rows[5:]) + "\n")
  with pytest.raises(oxford.OxfordFormatError, match=r"ins\.csv:5: .*not after"):
    oxford.load_session(root, OX_TRAIN)
  os.remove(ins)
  with pytest.raises(oxford.OxfordFormatError, match=r"gps/ins\.csv: missing"):
    oxford.load_session(root, OX_TRAIN)
  open(ins, "w").write("\n".join(rows) + "\n")
  os.remove(os.path.join(root, "models", "mono_rear_distortion_lut.bin"))
  with pytest.raises(oxford.OxfordFormatError, match=r"mono_rear_distortion_lut\.bin: missing"):
    oxford.load_session(root, OX_TRAIN)


# ---------------------------------------------------------------------------------------------
# End to end: python -m experiments.{nclt,oxford} --config smoke.


def _expected_metric_keys():
  """The keys every KITTI run writes per method and DoF (the same evaluation code)."""
  from bevodom_jax.eval import metrics as metrics_lib
  path = np.cumsum(np.full(30, 1.5))
  gt = np.repeat(np.eye(4)[None], 30, axis=0)
  gt[:, 0, 3] = path
  m = metrics_lib.evaluate_trajectory(gt, gt.copy(), 10.0, pose_frame="cam")
  return {dof: set(m[dof]) | {"frame_step", "num_pairs"} for dof in ("3dof", "6dof")}


def _smoke(module, flag, root, tmp_path_factory):
  cwd = tmp_path_factory.mktemp(module.rsplit(".", 1)[-1] + "-run")
  res = subprocess.run([sys.executable, "-m", module, flag, root, "--config", "smoke",
                        "--workdir", "run"], cwd=cwd, env=_env(), capture_output=True, text=True,
                       timeout=1200)
  assert res.returncode == 0, res.stderr[-4000:]
  return os.path.join(cwd, "run")


@pytest.fixture(scope="session")
def nclt_smoke(nclt_root, tmp_path_factory):
  return _smoke("experiments.nclt", "--nclt-root", nclt_root, tmp_path_factory)


@pytest.fixture(scope="session")
def oxford_smoke(oxford_root, tmp_path_factory):
  return _smoke("experiments.oxford", "--oxford-root", oxford_root, tmp_path_factory)


def _check_run(workdir, test_seq):
  ev = os.path.join(workdir, "eval")
  for name in (f"{test_seq}.txt", f"{test_seq}_gt.txt", f"{test_seq}.tum", "metrics.json",
               "report.md"):
    assert os.path.getsize(os.path.join(ev, name)) > 0, name
  metrics = json.load(open(os.path.join(ev, "metrics.json")))
  assert set(metrics) == {test_seq}
  assert set(metrics[test_seq]) == {"bev_odom", "classical", "mean_motion"}
  want = _expected_metric_keys()
  for method, blocks in metrics[test_seq].items():
    assert set(blocks) == {"3dof", "6dof", "pair"}, method
    for dof in ("3dof", "6dof"):
      assert set(blocks[dof]) == want[dof], (method, dof)
    assert blocks["3dof"]["num_pairs"] == _FRAMES - 1
  cfg = json.load(open(os.path.join(workdir, "config.json")))
  assert cfg["data"]["test_sequences"] == [test_seq]


@pytest.mark.slow
def test_nclt_smoke_run_end_to_end(nclt_smoke):
  _check_run(nclt_smoke, "2012_03_17")


@pytest.mark.slow
def test_oxford_smoke_run_end_to_end(oxford_smoke):
  _check_run(oxford_smoke, "2019_01_15_13_06_37")
