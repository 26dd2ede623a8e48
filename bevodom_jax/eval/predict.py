"""A trained model on a stream of frames: image + K -> network input, load a model, pose per pair.

- `network_input(image, K, image_hw, image_rows)`: u8 RGB frame + K -> (u8 network image, K'),
  the NumPy twin of the TF pipeline's decode (`input_pipeline._decode_fn`): rows cut, bilinear
  resize with half-pixel centres in float32 (TF's `ResizeBilinear` arithmetic), rounded; K' = S @ K.
- `normalize_image(u8)`: ImageNet normalisation, the same float32 multiply-add as the pipeline.
- `read_intrinsics(path, key)`: K (and t2) of a KITTI calib.txt (`key`: P2, P0, ...) or a 3x3 file.
- `load_model(checkpoint, cfg)`: (config, variables) of a training workdir / checkpoint folder or
  of an `export_params` directory.
- `StreamPredictor`: encodes each frame once (encode + to_bev), keeps the previous frame's BEV and
  decodes each consecutive pair -> (x, y, yaw) of T_{t+1<-t}.

Importing this module never imports TensorFlow.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bevodom_jax import config as config_lib
from bevodom_jax import geometry
from bevodom_jax import poses as poses_lib
from bevodom_jax.data.input_pipeline import IMAGENET_MEAN, IMAGENET_STD
from bevodom_jax.eval import export as export_lib
from bevodom_jax.eval import inference
from bevodom_jax.models import bevodom
from bevodom_jax.train import checkpoint as checkpoint_lib
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib
from data_prep import kitti_layout

# Principal point further than this fraction of the image from its centre: K is of another size.
_PRINCIPAL_POINT_MARGIN = 0.3
_NORM_SCALE = (1.0 / (255.0 * IMAGENET_STD)).astype(np.float32)
_NORM_OFFSET = (-IMAGENET_MEAN / IMAGENET_STD).astype(np.float32)


class PredictError(ValueError):
  """A problem with the user's input (frames, calibration, checkpoint): one line, no traceback."""


# ---------------------------------------------------------------------------------------------
# Image + K -> network input.


def _resize_weights(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(lower i64, upper i64, lerp f32) per output index: TF ResizeBilinear, half-pixel centres."""
  scale = np.float32(in_size) / np.float32(out_size)
  x = (np.arange(out_size, dtype=np.float32) + np.float32(0.5)) * scale - np.float32(0.5)
  floor = np.floor(x)
  lower = np.maximum(floor.astype(np.int64), 0)
  upper = np.minimum(np.ceil(x).astype(np.int64), in_size - 1)
  return lower, upper, (x - floor).astype(np.float32)


def resize_bilinear(image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
  """u8[H, W, C] -> u8[h, w, C]: bilinear, half-pixel centres, float32, rounded half to even."""
  h, w = out_hw
  y0, y1, ly = _resize_weights(image.shape[0], h)
  x0, x1, lx = _resize_weights(image.shape[1], w)
  img = image.astype(np.float32)
  top, bottom = img[y0], img[y1]  # [h, W, C]
  lx = lx[None, :, None]
  top = top[:, x0] + (top[:, x1] - top[:, x0]) * lx
  bottom = bottom[:, x0] + (bottom[:, x1] - bottom[:, x0]) * lx
  out = top + (bottom - top) * ly[:, None, None]
  return np.clip(np.round(out), 0.0, 255.0).astype(np.uint8)


def network_input(image: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
                  image_rows: tuple[float, float] = (0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
  """(u8[h, w, 3], K' f32[3, 3]) of a u8[H0, W0, 3] RGB frame, exactly as training decodes it.

  Rows [top, bottom) x H0 are kept (cy shifts), then the frame is resized to `image_hw` and
  K' = S @ K with S = [[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]]; K is read as the
  records store it (float32), the product is float64.
  """
  h, w = (int(v) for v in image_hw)
  top_frac, bottom_frac = (float(v) for v in image_rows)
  if not 0.0 <= top_frac < bottom_frac <= 1.0:
    raise ValueError(f"data.image_rows: expected 0 <= top < bottom <= 1, got {image_rows}")
  K0 = np.asarray(K, np.float32).astype(np.float64)
  h0, w0 = image.shape[:2]
  if (top_frac, bottom_frac) != (0.0, 1.0):
    top, bottom = int(np.round(top_frac * h0)), int(np.round(bottom_frac * h0))
    image, h0 = image[top:bottom], bottom - top
    K0 = geometry.crop_intrinsics(K0, 0.0, float(top))
  if (h0, w0) != (h, w):
    image = resize_bilinear(image, (h, w))
  K_net = geometry.resize_intrinsics(K0, (h0, w0), (h, w))
  return np.ascontiguousarray(image), K_net.astype(np.float32)


def normalize_image(image: np.ndarray) -> np.ndarray:
  """u8[..., 3] RGB -> f32 ImageNet-normalised (the pipeline's x * 1 / (255 std) - mean / std)."""
  return image.astype(np.float32) * _NORM_SCALE + _NORM_OFFSET


def check_intrinsics(K: np.ndarray, image_size_wh: tuple[int, int], where: str) -> None:
  """Raises `PredictError` when K's principal point is far from the centre of a W x H image."""
  w, h = image_size_wh
  cx, cy = float(K[0, 2]), float(K[1, 2])
  if abs(cx / w - 0.5) > _PRINCIPAL_POINT_MARGIN or abs(cy / h - 0.5) > _PRINCIPAL_POINT_MARGIN:
    raise PredictError(f"{where}: K (cx {cx:g}, cy {cy:g}) does not fit the {w}x{h} frames (the "
                       "principal point is far from the image centre): a calibration of another "
                       "image size?")


def read_intrinsics(path: str, key: str = "P2") -> tuple[np.ndarray, np.ndarray]:
  """(K f64[3, 3], t f64[3]) from a KITTI calib.txt (`key: 12 numbers`, P = K [I | t]) or from a
  plain text file of 9 numbers (a 3x3 K; t = 0)."""
  try:
    with open(path) as f:
      text = f.read()
  except OSError as e:
    raise PredictError(f"--calib {path}: cannot read ({e.strerror})") from None
  try:
    if ":" in text:
      P = kitti_layout.read_calib(path, required=(key,))[key]
      if P.shape != (3, 4):
        raise PredictError(f"--calib {path}: field {key} is not a 3x4 matrix")
      return kitti_layout.intrinsics_from_p2(P, path)
    values = np.array([float(v) for v in text.replace(",", " ").split()], np.float64)
  except kitti_layout.KittiFormatError as e:
    raise PredictError(f"--calib: {e}") from None
  except ValueError:
    raise PredictError(f"--calib {path}: expected a KITTI calib.txt or 9 numbers (3x3 K)") from None
  if values.size != 9:
    raise PredictError(f"--calib {path}: expected 9 numbers (3x3 K), got {values.size}")
  K = values.reshape(3, 3)
  if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
    raise PredictError(f"--calib {path}: {K.tolist()} is not a pinhole K "
                       "([[fx, s, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0)")
  return K, np.zeros(3)


# ---------------------------------------------------------------------------------------------
# Loading a model.


def _read_json(path: str) -> dict[str, Any] | None:
  if not os.path.isfile(path):
    return None
  with open(path) as f:
    return json.load(f)


def _config_of(data: dict[str, Any], where: str) -> config_lib.Config:
  try:
    return config_lib.from_dict(config_lib.Config, data)
  except (ValueError, TypeError, KeyError) as e:
    raise PredictError(f"--checkpoint {where}: its config does not load ({e})") from None


def _check_shapes(cfg: config_lib.Config, variables: dict[str, Any], where: str) -> None:
  """Raises `PredictError` when `variables` do not fit the model of `cfg` (names, shapes)."""
  abstract = train_lib.abstract_train_state(cfg, sharding_lib.make_mesh(cfg.mesh))
  expected = {"params": abstract.params, "batch_stats": abstract.batch_stats}
  want = {k: (tuple(v.shape), str(v.dtype)) for k, v in export_lib._flatten(
      {c: t for c, t in expected.items() if t}).items()}
  have = {k: (tuple(np.shape(v)), str(np.asarray(v).dtype)) for k, v in
          export_lib._flatten(variables).items()}
  problems = [f"{k}: stored {have.get(k)} vs model {want.get(k)}" for k in sorted(set(want) | set(
      have)) if have.get(k) != want.get(k)]
  if problems:
    raise PredictError(f"--checkpoint {where}: does not fit the model of the config ("
                       f"{len(problems)} arrays differ, e.g. {'; '.join(problems[:3])})")


def load_model(checkpoint: str, cfg: config_lib.Config | None = None
               ) -> tuple[config_lib.Config, dict[str, Any]]:
  """(config, {"params", "batch_stats"} of host arrays) of `checkpoint`.

  `checkpoint`: an `export_params` directory (manifest.json; loads with NumPy), a training
  workdir (holding checkpoints/), its checkpoints folder or one step folder. `cfg` None: the
  config saved with the model (the export's manifest, the workdir's config.json); else `cfg`,
  which the stored arrays must fit (`PredictError` otherwise).
  """
  path = os.path.abspath(checkpoint)
  if not os.path.isdir(path):
    raise PredictError(f"--checkpoint {path}: no such folder")
  if os.path.isfile(os.path.join(path, "manifest.json")):
    try:
      manifest = export_lib.load_manifest(path)
      variables = export_lib.load_params(path)
    except (ValueError, FileNotFoundError) as e:
      raise PredictError(f"--checkpoint: {e}") from None
    if cfg is None:
      if not manifest.get("config"):
        raise PredictError(f"--checkpoint {path}: the export holds no config; pass --config")
      cfg = _config_of(manifest["config"], path)
    _check_shapes(cfg, variables, path)
    return cfg, variables
  ckpt_dir = os.path.join(path, "checkpoints") if os.path.isdir(
      os.path.join(path, "checkpoints")) else path
  workdir = os.path.dirname(ckpt_dir)
  if os.path.basename(ckpt_dir).isdigit():
    workdir = os.path.dirname(os.path.dirname(ckpt_dir))
  if cfg is None:
    saved = _read_json(os.path.join(workdir, "config.json"))
    if saved is None:
      raise PredictError(f"--checkpoint {path}: no config.json in {workdir}; pass --config")
    cfg = _config_of(saved, path)
  try:
    state = inference.load_state(cfg, ckpt_dir)
  except (inference.CheckpointLoadError, checkpoint_lib.CheckpointMismatchError) as e:
    raise PredictError(str(e)) from None
  with jax.transfer_guard("allow"):
    variables = jax.device_get({"params": state.inference_params,
                                "batch_stats": state.batch_stats})
  return cfg, {k: v for k, v in variables.items() if v}


# ---------------------------------------------------------------------------------------------
# Frames -> poses.


def rig_cam_to_ego(cfg: config_lib.Config, height_m: float | None,
                   rotation: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
  """(cam_to_ego f64[4, 4], warnings): KITTI's axes (or `rotation`), the camera `height_m` above
  the road (None: the config's, -lss.ground_z_m); warns where they differ from training's rig."""
  trained_height = -cfg.model.lss.ground_z_m
  cam_to_ego = np.array(poses_lib.CAM_TO_EGO, np.float64)
  warnings = []
  if rotation is not None:
    cam_to_ego[:3, :3] = rotation
    if np.abs(rotation - poses_lib.CAM_TO_EGO[:3, :3]).max() > 1e-6:
      warnings.append("the camera-to-ego rotation differs from the KITTI rig the model was "
                      "trained with; its poses may be off")
  if height_m is not None:
    cam_to_ego[2, 3] = cfg.model.lss.ground_z_m + height_m  # the road stays at ground_z_m
    if abs(height_m - trained_height) > 1e-6:
      warnings.append(f"camera height {height_m:g} m differs from the {trained_height:g} m the "
                      "model was trained with; metric scale may be off")
  return cam_to_ego, warnings


@dataclasses.dataclass
class StreamPredictor:
  """Frame by frame: each frame is encoded once; `push(frame)` -> (x, y, yaw) of T_{t<-t-1}
  (None for the first frame). Frames are f32[H, W, 3] normalised at `cfg.data.image_hw`.
  With `eval.mirror_average` the encode call takes the frame and its flip together (views
  [original, mirrored]) and the pose is `poses.mirror_average` of the two pairs' estimates."""

  cfg: config_lib.Config
  variables: dict[str, Any]
  K: np.ndarray  # f32[3, 3] of the network input
  cam_to_ego: np.ndarray  # f64[4, 4]
  encode_calls: int = 0  # frames encoded (a test counts them)

  def __post_init__(self):
    model = bevodom.BEVOdom(self.cfg.model)
    image_hw = tuple(self.cfg.data.image_hw)
    v_enc = bevodom.stage_variables(self.variables, "encode")
    v_bev = bevodom.stage_variables(self.variables, "to_bev")
    v_dec = bevodom.stage_variables(self.variables, "decode")
    v_refine = bevodom.stage_variables(self.variables, "refine")
    refine = self.cfg.model.decoder.refine
    self._mirror = self.cfg.eval.mirror_average

    def encode(frame, K, c2e):
      depth, context = model.apply(v_enc, frame, K, c2e, train=False, method="encode")
      return model.apply(v_bev, depth, context, K, c2e, image_hw=image_hw, train=False,
                         method="to_bev")

    def decode(bev_a, occ_a, bev_b, occ_b):
      # One pair per view: rows 2 v + t of the correlation's input (t = 0: previous frame).
      pairs = lambda a, b: jnp.stack([a, b], 1).reshape(-1, *a.shape[1:])
      bev, occupied = pairs(bev_a, bev_b), pairs(occ_a, occ_b)
      corr, valid = model.apply({}, bev, occupied, method="correlate")
      pose = model.apply(v_dec, corr, valid, train=False, method="decode")
      if refine:
        pose = model.apply(v_refine, bev, occupied, pose, train=False, method="refine")
      xyyaw = jnp.concatenate([pose["xy"].astype(jnp.float32),
                               poses_lib.cossin_to_yaw(pose["cossin"])[:, None]], axis=1)
      return poses_lib.mirror_average(xyyaw[0], xyyaw[1]) if self._mirror else xyyaw[0]

    self._encode, self._decode = jax.jit(encode), jax.jit(decode)
    K, c2e = np.asarray(self.K, np.float64)[None], np.asarray(self.cam_to_ego, np.float64)[None]
    if self._mirror:
      K_m, c2e_m = poses_lib.mirror_rig(K, c2e, image_hw[1])
      K, c2e = np.concatenate([K, K_m]), np.concatenate([c2e, c2e_m])
    self._K = jnp.asarray(K, jnp.float32)
    self._c2e = jnp.asarray(c2e, jnp.float32)
    self._prev = None

  def encode(self, frame: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """f32[H, W, 3] -> (bev, occupied) of the frame, one row per view (the counted,
    once-per-frame call)."""
    self.encode_calls += 1
    frames = np.asarray(frame)[None]
    if self._mirror:
      frames = np.concatenate([frames, frames[:, :, ::-1]])
    return self._encode(jnp.asarray(frames), self._K, self._c2e)

  def push(self, frame: np.ndarray) -> np.ndarray | None:
    cur = self.encode(frame)
    prev, self._prev = self._prev, cur
    if prev is None:
      return None
    return np.asarray(self._decode(*prev, *cur), np.float64)


def chain_step(pose: np.ndarray, rel_xyyaw: np.ndarray) -> np.ndarray:
  """P_{k+1} = P_k @ inv(T_{k+1<-k}) (`poses.chain_relative`, one step) from (x, y, yaw)."""
  return pose @ np.linalg.inv(poses_lib.se3_from_xyyaw(np.asarray(rel_xyyaw, np.float64)))
