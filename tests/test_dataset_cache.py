"""The per-sequence TFRecord cache (data_prep.kitti.build_cache): many splits, one cache."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from bevodom_jax import config as config_lib
from bevodom_jax import io_utils
from bevodom_jax.data import example_spec as spec
from bevodom_jax.data import input_pipeline as ip
from data_prep import fake_kitti, kitti, tfrecord_writer
from experiments import kitti as kitti_main

SEQS = {"00": 20, "01": 14, "02": 12, "03": 10}
SIZE = (64, 24)  # W, H
FPS = 8  # frames per shard
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  path = str(tmp_path_factory.mktemp("kitti"))
  fake_kitti.write_fake_layout(path, SEQS, image_size=SIZE)
  return path


@pytest.fixture
def writes(monkeypatch):
  """The shard files written (by plan), through the real writer."""
  real, written = tfrecord_writer.write_shard, []

  def counting(out_dir, plan, fp, examples):
    written.append(plan.file)
    return real(out_dir, plan, fp, examples)

  monkeypatch.setattr(tfrecord_writer, "write_shard", counting)
  return written


def _cfg(root, train, test):
  cfg = config_lib.Config()
  return dataclasses.replace(cfg, data=dataclasses.replace(
      cfg.data, kitti_root=root, train_sequences=train, test_sequences=test))


def _files(cache):
  """Every file under `cache` (relative path -> (size, sha256)), locks and all."""
  out = {}
  for dirpath, _, names in os.walk(cache):
    for n in names:
      p = os.path.join(dirpath, n)
      out[os.path.relpath(p, cache)] = (os.path.getsize(p), io_utils.sha256_file(p))
  return out


def test_two_splits_build_only_what_is_missing(root, tmp_path, writes, capsys):
  """The issue's scenario: train 00,01 / test 02, then train 00-02 / test 03 on the same root."""
  cache = str(tmp_path / "cache")
  cfg1, _ = kitti_main.prepare_data(_cfg(root, ("00", "01"), ("02",)), cache_dir=cache)
  ds_dir = cfg1.data.tfrecord_root
  assert ds_dir == kitti.dataset_cache_dir(root, cache) and ds_dir.startswith(cache + os.sep)
  assert sorted(set(f.split("-")[0] for f in writes)) == ["00", "01", "02"]
  first = _files(ds_dir)
  writes.clear()
  capsys.readouterr()
  cfg2, _ = kitti_main.prepare_data(_cfg(root, ("00", "01", "02"), ("03",)), cache_dir=cache)
  assert cfg2.data.tfrecord_root == ds_dir
  assert writes == ["03-00000-of-00001.tfrecord"]  # the run's default 256 frames per shard
  assert "sequence 03: building" in capsys.readouterr().err
  after = _files(ds_dir)
  assert {k: v for k, v in after.items() if not k.startswith("03")} == first  # untouched
  info = spec.read_manifest(ds_dir)
  assert sorted(info.sequences) == ["00", "01", "02", "03"]
  assert {n: (s.id, s.num_frames) for n, s in info.sequences.items()} == {
      n: (int(n), k) for n, k in SEQS.items()}
  assert not [n for n in os.listdir(ds_dir) if n.startswith(".")]  # no partial build left
  # Both splits read their sequences from the same cache.
  for name in ("00", "03"):
    seq = info.sequence(name)
    assert [os.path.dirname(s.file) for s in seq.shards] == [os.path.join(ds_dir, name)] * len(
        seq.shards)
  assert not os.path.exists(root + "-tfrecords")  # nothing beside the dataset


def test_same_split_same_shards_and_pairs_as_one_folder(root, tmp_path):
  """A split read from the cache gives the shard bytes and the pair order of a one-folder build."""
  flat, cache = str(tmp_path / "flat"), str(tmp_path / "cache")
  manifest = kitti.build_dataset(root, flat, ["00", "01", "02"], frames_per_shard=FPS,
                                 progress=False)
  kitti.build_cache(root, cache, ["02", "00", "01", "03"], frames_per_shard=FPS, progress=False)
  by_file = {s["file"]: s["sha256"] for s in manifest["shards"]}
  info_flat, info_cache = spec.read_manifest(flat), spec.read_manifest(cache)
  for name in ("00", "01", "02"):
    a, b = info_flat.sequence(name), info_cache.sequence(name)
    assert a.id == b.id and [(s.first_frame, s.num_frames) for s in a.shards] == [
        (s.first_frame, s.num_frames) for s in b.shards]
    for s in b.shards:
      assert io_utils.sha256_file(s.file) == by_file[os.path.basename(s.file)]
    np.testing.assert_array_equal(a.ego_poses, b.ego_poses)
  data = dataclasses.replace(config_lib.DataConfig(), train_sequences=("01", "00"),
                             pair_min_dist_m=0.5, pair_max_dist_m=4.0, shuffle_buffer=16)
  plans = [ip.TrainPlan(info, data, seed=3) for info in (info_flat, info_cache)]
  assert plans[0].examples_per_epoch == plans[1].examples_per_epoch > 0
  assert [os.path.basename(f) for f in plans[0].files] == [
      os.path.basename(f) for f in plans[1].files]
  for epoch in (0, 1):
    for g0, g1 in zip(plans[0].epoch(epoch), plans[1].epoch(epoch), strict=True):
      assert [os.path.basename(f) for f in g0.files] == [os.path.basename(f) for f in g1.files]
      np.testing.assert_array_equal(g0.pairs, g1.pairs)
  gt = [ip.sequence_ground_truth(r, "02", 2)["rel_3dof"] for r in (flat, cache)]
  np.testing.assert_array_equal(gt[0], gt[1])


def test_read_only_root_and_default_cache_location(root, tmp_path, monkeypatch):
  ro = str(tmp_path / "ro")
  shutil.copytree(root, ro)
  for dirpath, dirs, names in os.walk(ro, topdown=False):
    for n in names:
      os.chmod(os.path.join(dirpath, n), 0o444)
    os.chmod(dirpath, 0o555)
  before = {p: (os.stat(os.path.join(d, p)).st_mtime_ns) for d, _, ns in os.walk(ro) for p in ns}
  tree = sorted(os.path.relpath(os.path.join(d, n), ro) for d, ds, ns in os.walk(ro)
                for n in ds + ns)
  try:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(kitti.CACHE_ENV, raising=False)
    default = kitti.dataset_cache_dir(ro)
    assert default.startswith(str(tmp_path / "runs" / "cache" / "tfrecords") + os.sep)
    monkeypatch.setenv(kitti.CACHE_ENV, str(tmp_path / "envcache"))
    ds_dir = kitti.dataset_cache_dir(ro)
    assert ds_dir.startswith(str(tmp_path / "envcache" / "tfrecords") + os.sep)
    assert kitti.build_cache(ro, ds_dir, ["01"], frames_per_shard=FPS, progress=False) == {
        "01": "built"}
    assert spec.read_manifest(ds_dir).sequence("01").num_frames == SEQS["01"]
  finally:
    for dirpath, _, _ in os.walk(ro):
      os.chmod(dirpath, 0o755)
  assert sorted(os.path.relpath(os.path.join(d, n), ro) for d, ds, ns in os.walk(ro)
                for n in ds + ns) == tree  # nothing written into the dataset
  assert {p: (os.stat(os.path.join(d, p)).st_mtime_ns) for d, _, ns in os.walk(ro)
          for p in ns} == before


def test_changed_source_is_rebuilt_and_overwrite_forces_it(root, tmp_path, writes, capsys):
  src = str(tmp_path / "src")
  shutil.copytree(root, src)
  cache = str(tmp_path / "cache")
  kitti.build_cache(src, cache, ["00", "03"], frames_per_shard=FPS, progress=False)
  old_hash = spec.read_manifest(cache).content_hash
  writes.clear()
  capsys.readouterr()
  img = os.path.join(src, "sequences", "03", "image_2", "000004.png")
  other = os.path.join(src, "sequences", "03", "image_2", "000005.png")
  shutil.copyfile(other, img)  # a different (valid) frame 4
  status = kitti.build_cache(src, cache, ["00", "03"], frames_per_shard=FPS, progress=False)
  assert status == {"00": "reused", "03": "rebuilt"}
  err = capsys.readouterr().err
  assert "sequence 03: source changed" in err and os.path.join(cache, "03") in err
  assert writes == ["03-00000-of-00002.tfrecord", "03-00001-of-00002.tfrecord"]
  info = spec.read_manifest(cache)
  assert info.content_hash != old_hash
  shard = info.sequence("03").shards[0].file
  tf = ip.import_tf()
  raw = list(tf.data.TFRecordDataset(shard).as_numpy_iterator())[4]
  png = tf.train.Example.FromString(raw).features.feature["image/png"].bytes_list.value[0]
  assert png == open(other, "rb").read()
  assert not [n for n in os.listdir(cache) if n.startswith(".")]
  writes.clear()
  status = kitti.build_cache(src, cache, ["00"], frames_per_shard=FPS, overwrite=True,
                             progress=False)
  assert status == {"00": "rebuilt"} and len(writes) == 3
  assert "forced" in capsys.readouterr().err
  assert spec.read_manifest(cache).content_hash == info.content_hash  # same sources, same data


_WORKER = """
import json, os, sys, time
from data_prep import kitti
root, cache, tag = sys.argv[1:4]
open(tag + ".ready", "w").close()
while not os.path.exists(os.path.join(os.path.dirname(tag), "go")):
  time.sleep(0.01)
status = kitti.build_cache(root, cache, ["00", "01", "02"], frames_per_shard=%d, progress=False)
print(json.dumps(status))
""" % FPS


@pytest.mark.slow  # two fresh processes (TF imports): ~45 s on 2 shared cores
def test_two_concurrent_builds_make_one_complete_cache(root, tmp_path):
  cache, ref = str(tmp_path / "cache"), str(tmp_path / "ref")
  env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
  procs = [subprocess.Popen([sys.executable, "-c", _WORKER, root, cache, str(tmp_path / f"w{k}")],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True) for k in range(2)]
  try:
    deadline = time.time() + 120
    while not all(os.path.exists(tmp_path / f"w{k}.ready") for k in range(2)):
      assert time.time() < deadline and all(p.poll() is None for p in procs), "worker died"
      time.sleep(0.05)
    (tmp_path / "go").touch()  # both start building at the same moment
    outs = [p.communicate(timeout=300) for p in procs]
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  for p, (out, err) in zip(procs, outs):
    assert p.returncode == 0, err
  statuses = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
  for name in ("00", "01", "02"):  # each sequence built once, found built by the other process
    assert sorted(s[name] for s in statuses) == ["built", "reused"], statuses
  kitti.build_cache(root, ref, ["00", "01", "02"], frames_per_shard=FPS, progress=False)
  got, want = spec.read_manifest(cache), spec.read_manifest(ref)
  assert got.content_hash == want.content_hash
  assert {k: v for k, v in _files(cache).items() if not k.endswith(".lock")} == {
      k: v for k, v in _files(ref).items() if not k.endswith(".lock")}
  assert sorted(os.listdir(cache)) == ["00", "00.lock", "01", "01.lock", "02", "02.lock"]


def test_cache_reader_and_cli_errors(root, tmp_path, capsys):
  cache = str(tmp_path / "cache")
  kitti.build_cache(root, cache, ["01"], frames_per_shard=FPS, progress=False)
  with pytest.raises(spec.DatasetError, match="per-sequence cache.*no sequence '02'"):
    spec.read_manifest(cache).sequence("02")
  shutil.copytree(os.path.join(cache, "01"), os.path.join(cache, "zz"))
  with pytest.raises(spec.DatasetError, match=r"zz/manifest.json: holds sequences \['01'\]"):
    spec.read_manifest(cache)
  shutil.rmtree(os.path.join(cache, "zz"))
  assert kitti.main(["--kitti-root", root, "--out", "x", "--cache-dir", cache]) == 2
  assert "exactly one of --out" in capsys.readouterr().err
  assert kitti.main(["--kitti-root", root, "--cache-dir", str(tmp_path / "c2"), "--sequences",
                     "01", "--frames-per-shard", str(FPS), "--no-progress"]) == 0
  ds_dir = kitti.dataset_cache_dir(root, str(tmp_path / "c2"))
  assert "01 built" in capsys.readouterr().out
  assert spec.read_manifest(ds_dir).content_hash == spec.read_manifest(cache).content_hash
  assert kitti.cache_sequence_id("09") == 9
  assert kitti.cache_sequence_id("city_a") == kitti.cache_sequence_id("city_a") >= 0
