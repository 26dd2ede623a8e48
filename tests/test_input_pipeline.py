"""tf.data pipeline over the TFRecord dataset (bevodom_jax.data.input_pipeline)."""

import dataclasses
import gc
import os
import shutil

import cv2
import numpy as np
import pytest

from bevodom_jax import config as config_lib
from bevodom_jax.data import example_spec as spec
from bevodom_jax.data import input_pipeline as ip
from bevodom_jax.reference import pairs
from bevodom_jax.train import sharding as sharding_lib
from data_prep import fake_kitti, kitti

SEQS = {"00": 60, "01": 36, "09": 25}
SIZE = (160, 48)  # W, H
HW = (52, 150)  # network input: H up-sampled, W down-sampled (as KITTI 376x1241 -> 384x1216)
CAM_TO_EGO = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float32)
DATA = dataclasses.replace(config_lib.DataConfig(), image_hw=HW, train_sequences=("00", "01"),
                           test_sequences=("09",), shuffle_buffer=32, prefetch=1,
                           num_parallel_calls=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("kitti"))
  truth = fake_kitti.write_fake_layout(root, SEQS, image_size=SIZE)
  out = str(tmp_path_factory.mktemp("tfrecords"))
  kitti.build_dataset(root, out, frames_per_shard=16, progress=False)  # 00: 4x15, 01: 3x12
  return root, out, truth


def _source_rgb(root, seq, i):
  bgr = cv2.imread(os.path.join(root, "sequences", seq, "image_2", f"{i:06d}.png"))
  return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _to_uint8_scale(images):
  return (images * ip.IMAGENET_STD + ip.IMAGENET_MEAN) * 255.0


def _planar(E):
  """SE(3) matrix of the planar projection (x, y, yaw) of a 6-DoF pose (loop-free twin)."""
  yaw = np.arctan2(E[1, 0], E[0, 0])
  P = np.eye(4)
  P[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
  P[:2, 3] = E[:2, 3]
  return P


def _expected_rel_3dof(E_i, E_j):
  T = np.linalg.inv(_planar(E_j)) @ _planar(E_i)
  return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def _seq_name(seq_id):
  return f"{int(seq_id):02d}"


def _batches(it, n):
  return [next(it) for _ in range(n)]


def test_refuses_a_folder_without_manifest(tmp_path):
  (tmp_path / "00-00000-of-00001.tfrecord").write_bytes(b"")
  with pytest.raises(spec.DatasetError, match="manifest.json not found"):
    ip.train_dataset(str(tmp_path), DATA, global_batch=2, seed=0)
  with pytest.raises(spec.DatasetError, match="not a complete TFRecord dataset"):
    ip.eval_dataset(str(tmp_path), DATA, "09", batch_size=2, frame_step=1)


def test_train_batches_match_independent_computation(dataset):
  root, out, truth = dataset
  it = ip.train_dataset(out, DATA, global_batch=4, seed=1)
  batches = _batches(it, 3)
  b = batches[0]
  assert b["images"].shape == (4, 2, *HW, 3) and b["images"].dtype == np.float32
  assert {k: (v.shape, v.dtype.name) for k, v in b.items() if k != "images"} == {
      "K": ((4, 3, 3), "float32"), "cam_to_ego": ((4, 4, 4), "float32"),
      "rel_3dof": ((4, 3), "float32"), "rel_6dof": ((4, 4, 4), "float32"),
      "seq_id": ((4,), "int32"), "frame_ids": ((4, 2), "int32"), "mask": ((4,), "bool")}
  diffs = []
  for b in batches:
    assert b["mask"].all()
    for k in range(4):
      seq = _seq_name(b["seq_id"][k])
      i, j = b["frame_ids"][k]
      for t, f in enumerate((i, j)):  # bilinear resize, half-pixel centres, as cv2 INTER_LINEAR
        ref = cv2.resize(_source_rgb(root, seq, f), HW[::-1], interpolation=cv2.INTER_LINEAR)
        diffs.append(np.abs(_to_uint8_scale(b["images"][k, t]) - ref.astype(np.float32)))
      K0 = truth[seq]["K"]
      sx, sy = HW[1] / SIZE[0], HW[0] / SIZE[1]
      K = [[K0[0, 0] * sx, 0, (K0[0, 2] + 0.5) * sx - 0.5],
           [0, K0[1, 1] * sy, (K0[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]]
      np.testing.assert_allclose(b["K"][k], K, rtol=1e-6, atol=1e-4)
      np.testing.assert_array_equal(b["cam_to_ego"][k], CAM_TO_EGO)
      E = truth[seq]["ego_poses"]
      np.testing.assert_allclose(b["rel_3dof"][k], _expected_rel_3dof(E[i], E[j]), atol=2e-6)
      np.testing.assert_allclose(b["rel_6dof"][k], np.linalg.inv(E[j]) @ E[i], atol=2e-6)
  diffs = np.stack(diffs)
  # cv2 rounds its 11-bit fixed-point weights: at most one grey level apart, rarely.
  assert diffs.max() <= 1.0 + 1e-3 and diffs.mean() < 0.25, (diffs.max(), diffs.mean())


def test_native_size_images_are_bit_exact(dataset):
  root, out, _ = dataset
  data = dataclasses.replace(DATA, image_hw=SIZE[::-1])
  b = next(ip.train_dataset(out, data, global_batch=4, seed=0))
  for k in range(4):
    for t in range(2):
      ref = _source_rgb(root, _seq_name(b["seq_id"][k]), b["frame_ids"][k, t])
      u = _to_uint8_scale(b["images"][k, t])
      assert np.abs(u - ref).max() < 1e-3
  np.testing.assert_array_equal(b["K"][0], dataset[2][_seq_name(b["seq_id"][0])]["K"]
                                .astype(np.float32))
  # uint8 batches (normalised on device) carry the same pixels and the same normalised values.
  u8 = next(ip.train_dataset(out, data, global_batch=4, seed=0, normalize=False))
  assert u8["images"].dtype == np.uint8
  np.testing.assert_array_equal(u8["frame_ids"], b["frame_ids"])
  np.testing.assert_array_equal(u8["images"], np.round(_to_uint8_scale(b["images"])))
  np.testing.assert_allclose(np.asarray(ip.normalize_images(u8["images"])), b["images"],
                             rtol=0, atol=1e-6)


def _project(K, cam_to_ego, p_ego):
  """Pixel (u, v) of the ego-frame point p through a pinhole camera (loop-free twin)."""
  q = np.linalg.inv(cam_to_ego) @ np.append(p_ego, 1.0)
  return np.array([K[0, 0] * q[0] / q[2] + K[0, 1] * q[1] / q[2] + K[0, 2],
                   K[1, 1] * q[1] / q[2] + K[1, 2]])


def test_mirrored_pairs_are_the_pairs_of_the_mirrored_world(dataset):
  """data.mirror_prob = 1: every pair flipped left-right, its camera the mirror image of the
  original (a point (x, y, z) seen at u appears, as (x, -y, z), at W - 1 - u) and its motion
  (x, -y, -yaw); the pairs drawn are the same as without mirroring."""
  _, out, _ = dataset
  data = dataclasses.replace(DATA, image_hw=SIZE[::-1])
  plain = next(ip.train_dataset(out, data, global_batch=4, seed=3))
  mirrored = next(ip.train_dataset(out, dataclasses.replace(data, mirror_prob=1.0),
                                   global_batch=4, seed=3))
  np.testing.assert_array_equal(mirrored["frame_ids"], plain["frame_ids"])
  np.testing.assert_array_equal(mirrored["images"], plain["images"][:, :, :, ::-1])
  np.testing.assert_allclose(mirrored["rel_3dof"], plain["rel_3dof"] * [1, -1, -1], atol=1e-7)
  flip_y = np.diag([1.0, -1.0, 1.0, 1.0])
  width = SIZE[0]
  rng = np.random.default_rng(0)
  # A rig with a lateral offset and a small roll, so that the mirrored extrinsic differs.
  c, s = np.cos(0.05), np.sin(0.05)
  rig = CAM_TO_EGO.astype(np.float64) @ np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0],
                                                  [0, 0, 0, 1]])
  rig[:3, 3] = [1.2, 0.3, 1.6]
  example = {"images": plain["images"][0], "K": plain["K"][0], "cam_to_ego": rig,
             "rel_3dof": plain["rel_3dof"][0], "rel_6dof": plain["rel_6dof"][0]}
  tf = ip.import_tf()
  got = {k: np.asarray(v) for k, v in ip._mirror_example(
      tf, {k: tf.constant(np.asarray(v, np.float32)) for k, v in example.items()}).items()}
  np.testing.assert_allclose(got["rel_6dof"], flip_y @ example["rel_6dof"] @ flip_y, atol=1e-6)
  assert abs(np.linalg.det(got["cam_to_ego"][:3, :3]) - 1.0) < 1e-5
  for _ in range(20):
    p = np.array([rng.uniform(4, 30), rng.uniform(-8, 8), rng.uniform(-1, 2)])
    u, v = _project(example["K"], rig, p)
    u2, v2 = _project(got["K"], got["cam_to_ego"], flip_y[:3, :3] @ p)
    np.testing.assert_allclose([u2, v2], [width - 1 - u, v], atol=2e-3)


def test_mirror_rate_and_range(dataset):
  _, out, _ = dataset
  info = spec.read_manifest(out)
  plan = ip.TrainPlan(info, dataclasses.replace(DATA, mirror_prob=0.5), seed=0)
  flags = np.concatenate([g.mirror for e in range(4) for g in plan.epoch(e)])
  assert 0.35 < flags.mean() < 0.65, flags.mean()
  assert not np.concatenate([g.mirror for g in ip.TrainPlan(info, DATA, seed=0).epoch(0)]).any()
  with pytest.raises(ValueError, match="data.mirror_prob"):
    ip.TrainPlan(info, dataclasses.replace(DATA, mirror_prob=1.5), seed=0)


@pytest.mark.parametrize("direction,max_frames", [("both", 0), ("forward", 0), ("forward", 2)])
def test_pair_candidates_match_data_prep_pairs(dataset, direction, max_frames):
  _, out, _ = dataset
  info = spec.read_manifest(out)
  data = dataclasses.replace(DATA, pair_min_dist_m=0.5, pair_direction=direction,
                             pair_max_frames=max_frames)
  for name in SEQS:
    p3 = info.sequence(name).ego_poses_3dof
    near, rot = ip.pair_candidates(p3, data)
    ref_near, ref_rot = pairs.train_pair_candidates(
        p3, min_dist=data.pair_min_dist_m, max_dist=data.pair_max_dist_m,
        rot_min_deg=data.rotation_min_deg, rot_max_deg=data.rotation_max_deg,
        forward_only=direction == "forward", max_gap=max_frames or None)
    if direction == "forward":
      assert all((np.flatnonzero(r) > i).all() for i, r in enumerate(near))
    if max_frames:
      assert all((np.flatnonzero(r) - i <= max_frames).all() for i, r in enumerate(near))
    assert [list(np.flatnonzero(r)) for r in near] == [list(r) for r in ref_near]
    assert [list(np.flatnonzero(r)) for r in rot] == [list(r) for r in ref_rot]
    assert rot.any() or max_frames  # the fixture has turns inside the yaw band (not in 2 frames)


def test_pair_candidates_band_edges():
  """Distances exactly on the band edges are candidates; the rotation list ignores min_dist."""
  data = dataclasses.replace(DATA, pair_min_dist_m=0.5, pair_max_dist_m=1.5,
                             rotation_min_deg=30.0, rotation_max_deg=60.0)
  yaw = np.deg2rad([0.0, 0.0, 30.01, 60.5, 59.99])
  p = np.stack([[0.0, 0.5, 1.5, 1.0, 0.25], np.zeros(5), yaw], 1)
  near, rot = ip.pair_candidates(p, data)
  assert [np.flatnonzero(r).tolist() for r in near] == [[1, 2, 3], [0, 2, 3], [0, 1, 3, 4],
                                                        [0, 1, 2, 4], [2, 3]]
  # From 0: 30.01 deg at 1.5 m in, 60.5 deg out, 59.99 deg at 0.25 m in (below min_dist: still
  # a rotation candidate, as in the authors' lists).
  assert [np.flatnonzero(r).tolist() for r in rot] == [[2, 4], [2, 4], [0, 1, 3], [2], [0, 1]]
  ref_near, ref_rot = pairs.train_pair_candidates(p, min_dist=0.5, max_dist=1.5, rot_min_deg=30.0,
                                                  rot_max_deg=60.0)
  assert [np.flatnonzero(r).tolist() for r in near] == [r.tolist() for r in ref_near]
  assert [np.flatnonzero(r).tolist() for r in rot] == [r.tolist() for r in ref_rot]
  forward, _ = ip.pair_candidates(p, dataclasses.replace(data, pair_direction="forward"))
  assert [np.flatnonzero(r).tolist() for r in forward] == [[1, 2, 3], [2, 3], [3, 4], [4], []]
  with pytest.raises(ValueError, match="data.pair_direction"):
    ip.pair_candidates(p, dataclasses.replace(data, pair_direction="backward"))


def test_pairs_respect_the_bands_and_the_rotation_rate(dataset):
  _, out, truth = dataset
  info = spec.read_manifest(out)
  data = dataclasses.replace(DATA, rotation_prob=0.7, pair_min_dist_m=0.5)
  plan = ip.TrainPlan(info, data, seed=5)
  by_file = {s.file: (s, info.sequence(_seq_name(s.seq_id))) for s in plan.shards}
  from_rot = []
  for epoch in range(150):
    for g in plan.epoch(epoch):
      frames = [(seq.name, s.first_frame + f) for s, seq in (by_file[x] for x in g.files)
                for f in range(s.num_frames)]
      shard_id = [x for x in g.files for _ in range(by_file[x][0].num_frames)]
      for (a, b), rot in zip(g.pairs, g.from_rot):
        (seq, i), (seq_j, j) = frames[a], frames[b]
        assert seq == seq_j and shard_id[a] == shard_id[b] and i != j
        p = info.sequence(seq).ego_poses_3dof
        d = np.hypot(*(p[j, :2] - p[i, :2]))
        dyaw = np.degrees(abs(np.angle(np.exp(1j * (p[j, 2] - p[i, 2])))))
        if rot:
          assert d <= data.pair_max_dist_m and 15.0 <= dyaw <= 45.0
        else:
          assert data.pair_min_dist_m <= d <= data.pair_max_dist_m
        s = by_file[shard_id[a]][0]
        li = i - s.first_frame
        if s.near[li].any() and s.rot[li].any():  # both lists: rotation with probability p
          from_rot.append(rot)
  n = len(from_rot)
  rate = np.mean(from_rot)
  assert n > 2000 and abs(rate - 0.7) < 4 * np.sqrt(0.7 * 0.3 / n), (n, rate)

  # The batches are exactly the plan's pairs, in order.
  it = ip.train_dataset(out, data, global_batch=4, seed=5)
  got = np.concatenate([b["frame_ids"] for b in _batches(it, 5)])
  expect = []
  for g in plan.epoch(0):
    starts = np.cumsum([0] + [by_file[x][0].num_frames for x in g.files])
    firsts = [by_file[x][0].first_frame for x in g.files]
    for a, b in g.pairs:
      k = np.searchsorted(starts, a, side="right") - 1
      expect.append((a - starts[k] + firsts[k], b - starts[k] + firsts[k]))
  np.testing.assert_array_equal(got, np.array(expect[:20]))


def test_every_frame_with_candidates_is_used_once_per_epoch(dataset):
  _, out, _ = dataset
  plan = ip.TrainPlan(spec.read_manifest(out), DATA, seed=0)
  for epoch in (0, 1):
    groups = plan.epoch(epoch)
    total = sum(len(g.pairs) for g in groups)
    assert total == plan.examples_per_epoch
    for g in groups:
      assert len(set(g.pairs[:, 0].tolist())) == len(g.pairs)
  a, b = plan.epoch(0), plan.epoch(1)
  assert [g.files for g in a] != [g.files for g in b] or any(
      not np.array_equal(x.pairs, y.pairs) for x, y in zip(a, b))


def test_rotation_repeat_oversamples_the_turning_frames(dataset):
  """`data.rotation_repeat` R: frames with a rotation-list candidate appear 1 + R times an
  epoch (each a fresh draw by the same rule), every other frame once; R = 0 is the old plan."""
  _, out, _ = dataset
  info = spec.read_manifest(out)
  data = dataclasses.replace(DATA, rotation_min_deg=5.0)
  base = ip.TrainPlan(info, data, seed=0)
  plan = ip.TrainPlan(info, dataclasses.replace(data, rotation_repeat=2), seed=0)
  turning = sum(int(s.turning.sum()) for s in plan.shards)
  assert 0 < turning < sum(int(s.valid.sum()) for s in plan.shards)
  assert plan.examples_per_epoch == base.examples_per_epoch + 2 * turning
  by_file = {s.file: s for s in plan.shards}
  for epoch in (0, 1):
    groups, old = plan.epoch(epoch), base.epoch(epoch)
    assert sum(len(g.pairs) for g in groups) == plan.examples_per_epoch
    for g, g0 in zip(groups, old):
      assert g.files == g0.files
      turning_local = np.concatenate([by_file[f].turning for f in g.files])
      counts = np.bincount(g.pairs[:, 0], minlength=len(turning_local))
      valid_local = np.concatenate([by_file[f].valid for f in g.files])
      np.testing.assert_array_equal(counts, np.where(turning_local, 3, valid_local.astype(int)))
      # The first draw of every frame is the R = 0 plan's.
      assert set(map(tuple, g0.pairs.tolist())) <= set(map(tuple, g.pairs.tolist()))
  with pytest.raises(ValueError, match="rotation_repeat"):
    ip.TrainPlan(info, dataclasses.replace(data, rotation_repeat=-1), seed=0)
  with pytest.raises(ValueError, match="rotation_repeat"):
    ip.TrainPlan(info, dataclasses.replace(data, rotation_repeat=1, pair_chain_length=2), seed=0)


def test_deterministic_and_exactly_resumable(dataset):
  _, out, _ = dataset
  data = dataclasses.replace(DATA, train_sequences=("01",))
  first = ip.train_dataset(out, data, global_batch=4, seed=3)
  steps_per_epoch = first.examples_per_epoch / 4
  n = int(steps_per_epoch) + 4  # past the first epoch boundary
  a = _batches(first, n)
  b = _batches(ip.train_dataset(out, data, global_batch=4, seed=3), n)
  for x, y in zip(a, b):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key])
  start = n - 6
  resumed = _batches(ip.train_dataset(out, data, global_batch=4, seed=3, start_step=start), 6)
  for x, y in zip(a[start:], resumed):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key])
  other = _batches(ip.train_dataset(out, data, global_batch=4, seed=4), 3)
  assert not all(np.array_equal(x["frame_ids"], y["frame_ids"]) for x, y in zip(a, other))


def test_frame_cache_gives_the_decoded_stream_and_reads_no_file_again(dataset, tmp_path):
  _, out, _ = dataset
  copy = str(tmp_path / "tfrecords")
  shutil.copytree(out, copy)
  streams = {}
  for cache_mb in (0, 64):
    data = dataclasses.replace(DATA, frame_cache_mb=cache_mb)
    streams[cache_mb] = ip.train_dataset(copy, data, global_batch=4, seed=3, start_step=2)
  gc.collect()  # the stream holds every Python object its tf.data functions call
  assert not streams[0].frame_cache and streams[64].frame_cache
  assert streams[64].frame_cache_mb == round((60 + 36) * 52 * 150 * 3 / 2**20, 1)  # 00 + 01
  epoch = streams[0].examples_per_epoch // 4
  first = {k: _batches(it, 2 * epoch) for k, it in streams.items()}  # every shard read once
  for x, y in zip(first[0], first[64]):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key], err_msg=key)
  os.rename(copy, copy + "-gone")  # the cached stream reads no file from here on
  later = _batches(streams[64], 2 * epoch)
  again = _batches(ip.train_dataset(out, DATA, global_batch=4, seed=3, start_step=2 + 2 * epoch),
                   2 * epoch)
  for x, y in zip(later, again):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key], err_msg=key)
  with pytest.raises(ip.import_tf().errors.NotFoundError):
    _batches(streams[0], 2 * epoch)  # the decoding stream opens the shards again
  with pytest.raises(ValueError, match="data.frame_cache_mb"):
    ip.train_dataset(out, dataclasses.replace(DATA, frame_cache_mb=-1), global_batch=4, seed=3)


def test_per_host_sharding_is_disjoint(dataset):
  _, out, _ = dataset
  hosts = [ip.train_dataset(out, DATA, global_batch=4, seed=0, process_index=k,
                            process_count=2) for k in range(2)]
  files = [set(h.files) for h in hosts]
  info = spec.read_manifest(out)
  all_files = {s.file for name in DATA.train_sequences for s in info.sequence(name).shards}
  assert not files[0] & files[1] and files[0] | files[1] == all_files
  for h, mine in zip(hosts, files):
    b = next(h)
    assert b["images"].shape[0] == 2
    ranges = [(s.sequence, s.first_frame, s.first_frame + s.num_frames)
              for name in DATA.train_sequences for s in info.sequence(name).shards
              if s.file in mine]
    for seq_id, (i, j) in zip(b["seq_id"], b["frame_ids"]):
      assert any(seq == _seq_name(seq_id) and lo <= i < hi and lo <= j < hi
                 for seq, lo, hi in ranges)
  with pytest.raises(ValueError, match="not divisible"):
    ip.train_dataset(out, DATA, global_batch=5, seed=0, process_count=2)


def test_eval_pairs_in_order_with_padding_and_metadata(dataset):
  root, out, truth = dataset
  ev = ip.eval_dataset(out, DATA, "09", batch_size=5, frame_step=2)
  frames = np.arange(0, 25, 2)
  assert (ev.num_pairs, ev.num_batches, ev.seq_id) == (12, 3, 9)
  np.testing.assert_array_equal(ev.frame_indices, frames)
  times = np.loadtxt(os.path.join(root, "sequences", "09", "times.txt"))
  np.testing.assert_array_equal(ev.timestamps, times[frames])
  E = truth["09"]["ego_poses"]
  np.testing.assert_allclose(ev.ego_poses, E[frames], atol=1e-9)
  expect_rel = np.array([_expected_rel_3dof(E[a], E[b]) for a, b in zip(frames, frames[1:])])
  np.testing.assert_allclose(ev.rel_3dof, expect_rel, atol=1e-9)
  batches = list(ev)
  assert len(batches) == 3 and list(ev)[0]["frame_ids"].tolist() == batches[0]["frame_ids"].tolist()
  mask = np.concatenate([b["mask"] for b in batches])
  np.testing.assert_array_equal(mask, np.arange(15) < 12)
  ids = np.concatenate([b["frame_ids"] for b in batches])[:12]
  np.testing.assert_array_equal(ids, np.stack([frames[:-1], frames[1:]], 1))
  rel = np.concatenate([b["rel_3dof"] for b in batches])[:12]
  np.testing.assert_allclose(rel, expect_rel, atol=2e-6)
  images = np.concatenate([b["images"] for b in batches])
  np.testing.assert_array_equal(images[1:12, 0], images[:11, 1])  # frame shared by neighbours
  for k in (0, 11):
    ref = cv2.resize(_source_rgb(root, "09", ids[k, 1]), HW[::-1], interpolation=cv2.INTER_LINEAR)
    assert np.abs(_to_uint8_scale(images[k, 1]) - ref).max() <= 1.0 + 1e-3
  assert all(b["images"].shape == (5, 2, *HW, 3) for b in batches)


def test_ground_truth_helpers(dataset):
  _, out, truth = dataset
  gt = ip.sequence_ground_truth(out, "01", frame_step=3)
  E = truth["01"]["ego_poses"]
  idx = np.arange(0, 36, 3)
  np.testing.assert_array_equal(gt["frame_indices"], idx)
  rel = np.array([_expected_rel_3dof(E[a], E[b]) for a, b in zip(idx, idx[1:])])
  np.testing.assert_allclose(gt["rel_3dof"], rel, atol=1e-9)
  both = [np.array([_expected_rel_3dof(truth[s]["ego_poses"][k], truth[s]["ego_poses"][k + 1])
                    for k in range(SEQS[s] - 1)]) for s in ("00", "01")]
  np.testing.assert_allclose(ip.mean_motion(out, ("00", "01")), np.concatenate(both).mean(0),
                             atol=1e-9)


def test_global_batch_on_the_device_mesh(dataset):
  import jax

  _, out, _ = dataset
  b = next(ip.train_dataset(out, DATA, global_batch=8, seed=0))
  mesh = jax.make_mesh((jax.device_count(),), ("data",))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
  g = sharding_lib.host_to_global(b, mesh)
  assert g["images"].shape == (8, 2, *HW, 3) and g["images"].sharding == sharding
  np.testing.assert_array_equal(np.asarray(g["frame_ids"]), b["frame_ids"])


def test_image_rows_keep_a_band_and_shift_k(dataset):
  root, out, truth = dataset
  data = dataclasses.replace(DATA, image_rows=(0.25, 1.0))
  b = next(ip.train_dataset(out, data, global_batch=4, seed=2))
  top = 12  # round(0.25 * 48)
  for k in range(4):
    seq = _seq_name(b["seq_id"][k])
    i = b["frame_ids"][k, 0]
    band = _source_rgb(root, seq, i)[top:]
    ref = cv2.resize(band, HW[::-1], interpolation=cv2.INTER_LINEAR).astype(np.float32)
    assert np.abs(_to_uint8_scale(b["images"][k, 0]) - ref).max() <= 1.0 + 1e-3
    K0 = truth[seq]["K"]
    sx, sy = HW[1] / SIZE[0], HW[0] / (SIZE[1] - top)
    K = [[K0[0, 0] * sx, 0, (K0[0, 2] + 0.5) * sx - 0.5],
         [0, K0[1, 1] * sy, (K0[1, 2] - top + 0.5) * sy - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(b["K"][k], K, rtol=1e-6, atol=1e-4)


def test_image_rows_out_of_range_is_named(dataset):
  with pytest.raises(ValueError, match="data.image_rows"):
    ip.train_dataset(dataset[1], dataclasses.replace(DATA, image_rows=(0.6, 0.4)),
                     global_batch=2, seed=0)


def test_pair_chains_share_frames_are_valid_and_resume_exactly(dataset):
  """`data.pair_chain_length` = 3: every group is whole chains of 3 pairs, pair k + 1 starting
  at pair k's second frame, one mirror flag per chain, each pair a candidate of its shard; the
  batches carry the chains (the shared frame's images equal) and resume exactly."""
  _, out, _ = dataset
  info = spec.read_manifest(out)
  data = dataclasses.replace(DATA, pair_chain_length=3, mirror_prob=0.5, pair_direction="forward")
  plan = ip.TrainPlan(info, data, seed=2)
  by_file = {s.file: s for s in plan.shards}
  starts = 0
  for epoch in range(3):
    for g in plan.epoch(epoch):
      offsets = np.cumsum([0] + [by_file[x].num_frames for x in g.files])
      chains = g.pairs.reshape(-1, 3, 2)
      np.testing.assert_array_equal(chains[:, 1:, 0], chains[:, :-1, 1])
      assert (g.mirror.reshape(-1, 3) == g.mirror.reshape(-1, 3)[:, :1]).all()
      for (a, b), rot in zip(g.pairs, g.from_rot):
        k = np.searchsorted(offsets, a, side="right") - 1
        assert offsets[k] <= b < offsets[k + 1]  # same shard
        s = by_file[g.files[k]]
        assert (s.rot if rot else s.near)[a - offsets[k], b - offsets[k]]
      starts += len(chains)
  assert starts > 10
  unchained = ip.TrainPlan(info, dataclasses.replace(data, pair_chain_length=1), seed=2)
  assert 0.5 < plan.examples_per_epoch / unchained.examples_per_epoch <= 1.0
  with pytest.raises(ValueError, match="data.pair_chain_length"):
    ip.train_dataset(out, data, global_batch=4, seed=2)  # 3 does not divide 4
  n = int(plan.examples_per_epoch / 6) + 3  # past the first epoch boundary
  a = _batches(ip.train_dataset(out, data, global_batch=6, seed=2), n)
  for b in a:
    chains = b["images"].reshape(2, 3, 2, *HW, 3)
    np.testing.assert_array_equal(chains[:, 1:, 0], chains[:, :-1, 1])
    np.testing.assert_array_equal(b["frame_ids"].reshape(2, 3, 2)[:, 1:, 0],
                                  b["frame_ids"].reshape(2, 3, 2)[:, :-1, 1])
  resumed = _batches(ip.train_dataset(out, data, global_batch=6, seed=2, start_step=n - 4), 4)
  for x, y in zip(a[n - 4:], resumed):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key])
