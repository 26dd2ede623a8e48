"""Test-time mirror averaging (`eval.mirror_average`): the flipped rig, the average, and the two
prediction paths (the evaluation's batches and `experiments.predict`'s frame stream)."""

import dataclasses

import jax
import numpy as np
import pytest

from bevodom_jax import config as config_lib
from bevodom_jax import poses
from bevodom_jax.bench import benchmark
from bevodom_jax.data import input_pipeline
from bevodom_jax.eval import export as export_lib
from bevodom_jax.eval import inference
from bevodom_jax.eval import predict as predict_lib
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib
from experiments.configs import kitti as presets

FLIP_Y = np.diag([1.0, -1.0, 1.0])


def _project(K, cam_to_ego, p_ego):
  """Pixel (u, v) of the ego-frame point p through a pinhole camera with skew."""
  q = np.linalg.inv(cam_to_ego) @ np.append(p_ego, 1.0)
  return np.array([K[0, 0] * q[0] / q[2] + K[0, 1] * q[1] / q[2] + K[0, 2],
                   K[1, 1] * q[1] / q[2] + K[1, 2]])


def _rig():
  """A camera with skew, a lateral offset and a small roll: every term of the mirror matters."""
  K = np.array([[300.0, 1.5, 151.3], [0.0, 290.0, 47.2], [0.0, 0.0, 1.0]])
  c, s = np.cos(0.05), np.sin(0.05)
  rig = poses.CAM_TO_EGO @ np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
  rig[:3, 3] = [1.2, 0.3, 1.6]
  return K, rig


def test_mirror_rig_sees_the_mirrored_world_at_the_flipped_column():
  K, rig = _rig()
  width = 320
  K_m, rig_m = poses.mirror_rig(K, rig, width)
  assert abs(np.linalg.det(rig_m[:3, :3]) - 1.0) < 1e-12
  rng = np.random.default_rng(0)
  for _ in range(20):
    p = np.array([rng.uniform(4, 30), rng.uniform(-8, 8), rng.uniform(-1, 2)])
    u, v = _project(K, rig, p)
    np.testing.assert_allclose(_project(K_m, rig_m, FLIP_Y @ p), [width - 1 - u, v], atol=1e-9)
  # Batched, and equal to the input pipeline's TF twin.
  tf = input_pipeline.import_tf()
  example = {"images": np.zeros((2, 8, width, 3), np.float32), "K": K.astype(np.float32),
             "cam_to_ego": rig.astype(np.float32), "rel_3dof": np.array([1.0, 0.2, 0.1], np.float32),
             "rel_6dof": np.eye(4, dtype=np.float32)}
  got = input_pipeline._mirror_example(tf, {k: tf.constant(v) for k, v in example.items()})
  K_b, rig_b = poses.mirror_rig(np.stack([K, K]), np.stack([rig, rig]), width)
  np.testing.assert_allclose(K_b[1], got["K"].numpy(), atol=1e-4)
  np.testing.assert_allclose(rig_b[1], got["cam_to_ego"].numpy(), atol=1e-6)


def test_mirror_average_values_and_equivariance():
  a = np.array([[1.0, 0.2, np.radians(10.0)]])
  b = np.array([[1.2, 0.0, np.radians(-20.0)]])  # the mirrored view saw a right turn of 20 deg
  got = poses.mirror_average(a, b)
  np.testing.assert_allclose(got, [[1.1, 0.1, np.radians(15.0)]], atol=1e-12)
  # Swapping the two views gives the mirror image of the average.
  np.testing.assert_allclose(poses.mirror_average(b, a), got * poses.MIRROR_3DOF, atol=1e-12)
  # An estimator that is already equivariant is unchanged.
  np.testing.assert_allclose(poses.mirror_average(a, a * poses.MIRROR_3DOF), a, atol=1e-12)
  # Angles near +-pi average through the unit vectors, not across the wrap.
  c = np.array([[0.0, 0.0, np.radians(179.0)]])
  d = np.array([[0.0, 0.0, np.radians(179.0)]])  # un-mirrored: -179 deg
  assert abs(abs(np.degrees(poses.mirror_average(c, d)[0, 2])) - 180.0) < 1e-9


@pytest.fixture(scope="module")
def smoke_model():
  cfg = presets.get_config("smoke")
  state = train_lib.create_train_state(cfg, sharding_lib.make_mesh(cfg.mesh), jax.random.key(0))
  height, width = cfg.data.image_hw
  rng = np.random.default_rng(1)
  frames = rng.standard_normal((4, height, width, 3)).astype(np.float32)
  K, cam_to_ego = benchmark.cameras(1, (height, width), seed=2)
  batch = {"images": np.stack([frames[:-1], frames[1:]], 1),
           "K": np.repeat(K, 3, 0), "cam_to_ego": np.repeat(cam_to_ego, 3, 0),
           "rel_3dof": np.zeros((3, 3), np.float32), "mask": np.ones(3, bool)}
  return cfg, state, frames, batch


def _with_mirror(cfg, on):
  return dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, mirror_average=on))


def test_averaged_prediction_is_mirror_equivariant(smoke_model):
  cfg, state, _, batch = smoke_model
  flipped = inference.mirror_batch(batch)
  plain = inference.make_predict_fn(_with_mirror(cfg, False), state)
  p, q = plain(batch), plain(flipped)
  # A random network is not equivariant by itself (else this test could not fail) ...
  assert np.max(np.abs(q * poses.MIRROR_3DOF - p)) > 1e-3
  averaged = inference.make_predict_fn(_with_mirror(cfg, True), state)
  got = averaged(batch)
  np.testing.assert_allclose(got, poses.mirror_average(p, q), atol=1e-6)
  # ... the average is: the flipped pairs give its mirror image.
  np.testing.assert_allclose(averaged(flipped), got * poses.MIRROR_3DOF, atol=1e-6)
  # A batch that does not fill the devices is padded before mirroring; same rows.
  np.testing.assert_allclose(averaged({k: v[:1] for k, v in batch.items()}), got[:1], atol=1e-6)


@pytest.mark.parametrize("mirror", [False, True])
def test_frame_stream_equals_the_batches(smoke_model, mirror):
  cfg, state, frames, batch = smoke_model
  cfg = _with_mirror(cfg, mirror)
  want = inference.make_predict_fn(cfg, state)(batch)
  stream = predict_lib.StreamPredictor(cfg, export_lib._variables_of(state), batch["K"][0],
                                       batch["cam_to_ego"][0])
  got = [stream.push(f) for f in frames]
  assert got[0] is None and stream.encode_calls == len(frames)
  np.testing.assert_allclose(np.stack(got[1:]), want, atol=1e-5)


def test_config_key():
  cfg = config_lib.apply_overrides(presets.get_config("paper"), ["eval.mirror_average=true"])
  assert cfg.eval.mirror_average and not presets.get_config("paper").eval.mirror_average
