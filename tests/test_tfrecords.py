"""KITTI layout -> TFRecord shards + manifest (data_prep.kitti, tfrecord_writer, tfds_builder)."""

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from bevodom_jax import io_utils
from bevodom_jax.data import example_spec as spec
from data_prep import fake_kitti, kitti, kitti_layout, tfrecord_writer

SEQS = {"00": 30, "03": 20}
SIZE = (160, 48)  # W, H
FRAMES_PER_SHARD = 12  # -> 00: 3 shards of 10, 03: 2 shards of 10
CAM_TO_EGO = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def layout(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("kitti"))
  truth = fake_kitti.write_fake_layout(root, SEQS, image_size=SIZE)
  return root, truth


@pytest.fixture(scope="module")
def built(layout, tmp_path_factory):
  out = str(tmp_path_factory.mktemp("tfrecords"))
  manifest = kitti.build_dataset(layout[0], out, frames_per_shard=FRAMES_PER_SHARD,
                                 progress=False)
  return out, manifest


def _records(path):
  """Every Example of a TFRecord file as {feature: bytes | list}."""
  from bevodom_jax.data.input_pipeline import import_tf

  tf = import_tf()
  out = []
  for raw in tf.data.TFRecordDataset(path).as_numpy_iterator():
    ex = tf.train.Example.FromString(raw)
    row = {}
    for name, feat in ex.features.feature.items():
      kind = feat.WhichOneof("kind")
      row[name] = list(getattr(feat, kind).value)
    out.append(row)
  return out


def _calib_p2(path):
  for line in open(path):
    if line.startswith("P2:"):
      return np.array([float(v) for v in line.split()[1:]]).reshape(3, 4)
  raise AssertionError(f"{path}: no P2")


def _run_cli(*args):
  env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
  return subprocess.run([sys.executable, "-m", "data_prep.kitti", *args], capture_output=True,
                        text=True, cwd=REPO, env=env, timeout=120)


@pytest.mark.slow
def test_importing_the_package_does_not_import_tensorflow():
  code = ("import sys, bevodom_jax, bevodom_jax.data.example_spec, "
          "bevodom_jax.data.input_pipeline, data_prep.kitti, data_prep.tfrecord_writer; "
          "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
          "('tensorflow', 'tensorflow_datasets')); print(bad); assert not bad")
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                       timeout=120)
  assert res.returncode == 0, res.stdout + res.stderr


def test_shards_and_manifest(built):
  out, manifest = built
  info = spec.read_manifest(out)
  assert info.content_hash == manifest["content_hash"] == spec.content_hash(manifest)
  assert [s["file"] for s in manifest["shards"]] == [
      "00-00000-of-00003.tfrecord", "00-00001-of-00003.tfrecord", "00-00002-of-00003.tfrecord",
      "03-00000-of-00002.tfrecord", "03-00001-of-00002.tfrecord"]
  assert {s["name"]: (s["id"], s["num_frames"]) for s in manifest["sequences"]} == {
      "00": (0, 30), "03": (3, 20)}
  assert manifest["image_size"] == list(SIZE)
  for name, n in SEQS.items():
    seq = info.sequence(name)
    assert seq.num_frames == n and seq.ego_poses.shape == (n, 4, 4)
    first = 0
    for shard in seq.shards:  # contiguous, ordered, and the file holds what the manifest says
      assert shard.first_frame == first
      rows = _records(shard.file)
      assert len(rows) == shard.num_frames
      assert [r["frame/index"][0] for r in rows] == list(range(first, first + shard.num_frames))
      first += shard.num_frames
    assert first == n
  for rec in manifest["shards"]:
    path = os.path.join(out, rec["file"])
    assert os.path.getsize(path) == rec["num_bytes"]
    assert io_utils.sha256_file(path) == rec["sha256"]
  assert not [f for f in os.listdir(out) if f.endswith(spec.TMP_SUFFIX)]


def test_records_round_trip_every_frame(layout, built):
  """PNG bytes, pixels, K (from the calib file), ego poses (from the generator) come back."""
  root, truth = layout
  out, _ = built
  info = spec.read_manifest(out)
  for name in SEQS:
    seq_dir = os.path.join(root, "sequences", name)
    p2 = _calib_p2(os.path.join(seq_dir, "calib.txt"))
    times = np.loadtxt(os.path.join(seq_dir, "times.txt"))
    ego = truth[name]["ego_poses"]
    rows = [r for s in info.sequence(name).shards for r in _records(s.file)]
    for i, r in enumerate(rows):
      path = os.path.join(seq_dir, "image_2", f"{i:06d}.png")
      png = r["image/png"][0]
      assert png == open(path, "rb").read()  # the file's bytes, unchanged
      rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR),
                         cv2.COLOR_BGR2RGB)
      np.testing.assert_array_equal(rgb, kitti_layout.load_image_rgb(path))
      assert (r["image/width"][0], r["image/height"][0]) == SIZE
      np.testing.assert_array_equal(np.array(r["camera/K"]).reshape(3, 3),
                                    p2[:, :3].astype(np.float32))
      np.testing.assert_array_equal(np.array(r["camera/cam_to_ego"]).reshape(4, 4), CAM_TO_EGO)
      pose = np.frombuffer(r["pose/ego"][0], "<f8").reshape(4, 4)
      np.testing.assert_allclose(pose, ego[i], rtol=0, atol=1e-9)
      pose3 = np.frombuffer(r["pose/ego_3dof"][0], "<f8")
      np.testing.assert_allclose(
          pose3, [ego[i, 0, 3], ego[i, 1, 3], np.arctan2(ego[i, 1, 0], ego[i, 0, 0])],
          rtol=0, atol=1e-9)
      assert np.frombuffer(r["frame/timestamp"][0], "<f8")[0] == times[i]
      assert r["frame/index"] == [i] and r["sequence/name"] == [name.encode()]
      assert r["sequence/id"] == [int(name)]


def test_interrupted_build_is_incomplete_and_resumes(layout, built, tmp_path, monkeypatch):
  root, _ = layout
  out = str(tmp_path / "ds")
  real_write = tfrecord_writer.write_shard
  calls = []

  def write_then_die(out_dir, plan, fp, examples):
    if len(calls) == 2:
      raise KeyboardInterrupt  # "killed" after two finished shards
    calls.append(plan.file)
    return real_write(out_dir, plan, fp, examples)

  monkeypatch.setattr(tfrecord_writer, "write_shard", write_then_die)
  with pytest.raises(KeyboardInterrupt):
    kitti.build_dataset(root, out, frames_per_shard=FRAMES_PER_SHARD, progress=False)
  assert not os.path.exists(os.path.join(out, spec.MANIFEST_NAME))
  with pytest.raises(spec.DatasetError, match="not a complete TFRecord dataset"):
    spec.read_manifest(out)
  # A kill in the middle of a shard (or of the manifest) leaves temp files behind; an older build
  # with another shard count leaves shards that the new plan does not have.
  for junk in ("00-00002-of-00003.tfrecord.tmp", "manifest.json.tmp", "00-00004-of-00005.tfrecord",
               "00-00004-of-00005.tfrecord.done.json"):
    with open(os.path.join(out, junk), "wb") as f:
      f.write(b"partial")
  kept = {f: os.stat(os.path.join(out, f)).st_mtime_ns for f in calls}

  rewritten = []

  def counting(out_dir, plan, fp, examples):
    rewritten.append(plan.file)
    return real_write(out_dir, plan, fp, examples)

  monkeypatch.setattr(tfrecord_writer, "write_shard", counting)
  manifest = kitti.build_dataset(root, out, frames_per_shard=FRAMES_PER_SHARD, progress=False)
  assert rewritten == [f for f in (s["file"] for s in manifest["shards"]) if f not in kept]
  assert {f: os.stat(os.path.join(out, f)).st_mtime_ns for f in calls} == kept
  assert sorted(os.listdir(out)) == sorted(
      [spec.MANIFEST_NAME] + [s["file"] + e for s in manifest["shards"]
                              for e in ("", spec.DONE_SUFFIX)])
  # The resumed build holds exactly the data of an uninterrupted one.
  assert manifest["content_hash"] == built[1]["content_hash"]

  # A finished shard that was cut short afterwards is detected by its size and rewritten.
  os.remove(os.path.join(out, spec.MANIFEST_NAME))
  victim = os.path.join(out, manifest["shards"][1]["file"])
  with open(victim, "r+b") as f:
    f.truncate(100)
  rewritten.clear()
  manifest = kitti.build_dataset(root, out, frames_per_shard=FRAMES_PER_SHARD, progress=False)
  assert rewritten == [manifest["shards"][1]["file"]]
  assert manifest["content_hash"] == built[1]["content_hash"]


def test_rerun_is_a_no_op_and_a_different_dataset_needs_overwrite(layout, built, tmp_path,
                                                                  monkeypatch):
  root, _ = layout
  out = str(tmp_path / "copy")
  shutil.copytree(built[0], out)

  def no_write(*args):
    raise AssertionError("a complete, up-to-date dataset must not be rewritten")

  monkeypatch.setattr(tfrecord_writer, "write_shard", no_write)
  again = kitti.build_dataset(root, out, frames_per_shard=FRAMES_PER_SHARD, progress=False)
  assert again["content_hash"] == built[1]["content_hash"]
  with pytest.raises(kitti.BuildError, match="--overwrite"):
    kitti.build_dataset(root, out, ["03"], frames_per_shard=FRAMES_PER_SHARD, progress=False)
  assert spec.read_manifest(out).content_hash == built[1]["content_hash"]
  monkeypatch.undo()
  only03 = kitti.build_dataset(root, out, ["03"], frames_per_shard=FRAMES_PER_SHARD,
                               overwrite=True, progress=False)
  assert [s["name"] for s in only03["sequences"]] == ["03"]
  assert sorted(f for f in os.listdir(out) if f.endswith(".tfrecord")) == [
      "03-00000-of-00002.tfrecord", "03-00001-of-00002.tfrecord"]


@pytest.mark.slow
def test_cli_missing_root_exits_with_a_message(tmp_path):
  res = _run_cli("--kitti-root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"))
  assert res.returncode == 2
  assert res.stderr.startswith("error: ") and "nowhere" in res.stderr
  assert "Traceback" not in res.stderr


@pytest.mark.parametrize("damage, expect", [
    ("truncate_png", "truncated PNG"),
    ("not_png", "not a PNG"),
    ("bad_calib", "calib.txt"),
    ("missing_poses", "poses"),
])
def test_cli_bad_input_exits_nonzero_and_leaves_no_dataset(layout, tmp_path, capsys, damage,
                                                           expect):
  root = str(tmp_path / "kitti")
  shutil.copytree(layout[0], root)
  seq_dir = os.path.join(root, "sequences", "03")
  victim = os.path.join(seq_dir, "image_2", "000013.png")
  if damage == "truncate_png":
    data = open(victim, "rb").read()
    open(victim, "wb").write(data[:len(data) // 2])
  elif damage == "not_png":
    cv2.imwrite(victim.replace(".png", ".jpg"), np.zeros((SIZE[1], SIZE[0], 3), np.uint8))
    os.replace(victim.replace(".png", ".jpg"), victim)
  elif damage == "bad_calib":
    lines = open(os.path.join(seq_dir, "calib.txt")).read().splitlines()
    lines[2] = " ".join(lines[2].split()[:-1])  # P2 with 11 numbers
    open(os.path.join(seq_dir, "calib.txt"), "w").write("\n".join(lines) + "\n")
  else:
    os.remove(os.path.join(root, "poses", "03.txt"))
  out = str(tmp_path / "out")
  rc = kitti.main(["--kitti-root", root, "--out", out, "--sequences", "00,03",
                   "--frames-per-shard", "12", "--no-progress"])
  err = capsys.readouterr().err
  assert rc == 2
  assert err.startswith("error: ") and expect in err, err
  if damage in ("truncate_png", "not_png"):
    assert victim in err
  assert not os.path.exists(os.path.join(out, spec.MANIFEST_NAME))


def test_cli_help_documents_itself(capsys):
  with pytest.raises(SystemExit) as e:
    kitti.main(["--help"])
  assert e.value.code == 0
  text = capsys.readouterr().out
  assert "--kitti-root" in text and "--sequences" in text and "manifest.json" in text


def test_spec_checks_values_and_plans_balanced_shards():
  values = {
      "image/png": b"x", "image/height": 2, "image/width": 3, "camera/K": np.eye(3),
      "camera/cam_to_ego": np.eye(4), "pose/ego": np.eye(4), "pose/ego_3dof": np.zeros(3),
      "sequence/name": "00", "sequence/id": 0, "frame/index": 1, "frame/timestamp": 0.5}
  assert spec.frame_values(values)["camera/K"].dtype == np.float32
  with pytest.raises(ValueError, match="camera/K: expected shape"):
    spec.frame_values(dict(values, **{"camera/K": np.eye(4)}))
  with pytest.raises(ValueError, match="non-finite"):
    spec.frame_values(dict(values, **{"pose/ego_3dof": [0.0, np.nan, 0.0]}))
  with pytest.raises(ValueError, match="missing"):
    spec.frame_values({k: v for k, v in values.items() if k != "frame/index"})
  plans = tfrecord_writer.plan_shards([("00", 1101), ("09", 5)], 256)
  sizes = [p.num_frames for p in plans if p.sequence == "00"]
  assert len(sizes) == 5 and sum(sizes) == 1101 and max(sizes) - min(sizes) <= 1
  assert plans[-1].file == "09-00000-of-00001.tfrecord"
  assert spec.SHARD_RE.match(plans[0].file)


def test_tfds_builder_builds_the_fixture(layout, tmp_path):
  from data_prep import tfds_builder
  import tensorflow_datasets as tfds

  root, truth = layout
  builder = tfds_builder.build(root, str(tmp_path / "tfds"))
  assert {k: v.num_examples for k, v in builder.info.splits.items()} == SEQS
  rows = list(tfds.as_numpy(builder.as_dataset(split="03")))
  assert [int(r["frame_index"]) for r in rows] == list(range(SEQS["03"]))  # in frame order
  p2 = _calib_p2(os.path.join(root, "sequences", "03", "calib.txt"))
  for i in (0, 7, 19):
    path = os.path.join(root, "sequences", "03", "image_2", f"{i:06d}.png")
    np.testing.assert_array_equal(rows[i]["image"], kitti_layout.load_image_rgb(path))
    np.testing.assert_array_equal(rows[i]["K"], p2[:, :3].astype(np.float32))
    np.testing.assert_allclose(rows[i]["ego_pose"], truth["03"]["ego_poses"][i], atol=1e-9)
    assert rows[i]["sequence"] == b"03" and rows[i]["sequence_id"] == 3
