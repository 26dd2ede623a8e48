"""`python -m experiments.matchability`: can the BEV correlation see the motion at all?

No training. Hand-made texture features (high-passed intensity and its x / y gradients) of each
frame are averaged over the cells of a feature map of the given (row, column) stride, lifted with
the ground-plane depth (the model's `lss.ground_depth_prior`, sharpened) through the model's own
`lss.lift_splat`, made zero-mean over the occupied BEV cells and correlated with the model's
correlation op. For each pair (t, t + frame_step) the shift with the largest correlation summed
over the cells whose whole window is occupied is compared with the mean GT shift of those cells
(`losses.flow_targets`, the flow loss's targets). Printed per stride: the mean |argmax - GT| in
cells (x forward, y left) beside the error of always guessing the mean shift.

On the default world at 96 x 320 (DESIGN.md, "Learning on CPU"): the argmax misses by more than
the mean guess at row stride 8 and 4 and follows the motion at row stride 2, i.e. the lifted rows
must be ~2 input pixels apart before forward motion shows up in the BEV at 0.8 m cells.

  python -m experiments.matchability --sequence 07 --row-strides 8,4,2

`--model` asks the same of the preset's own network at init (random weights, `--set` overrides):
its correlation volume on the same pairs, the argmax of its sum over the fully occupied cells,
and the per-cell soft-argmax end-point error at the flow loss's temperature. A network whose
correlation misses by more than the mean guess at init has to learn matching before the decoder
can learn the speed (DESIGN.md, "Learning on CPU", fourth round).

  python -m experiments.matchability --sequence 07 --model \
      --set model.encoder.lift_rows=4 --set model.encoder.fine_highpass_sigma=3 \
      --set model.encoder.zero_init_head=true --set model.correlation.feature_norm=centre
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import bevodom_jax  # noqa: F401  (XLA flags before JAX starts)
import cv2
import jax
import jax.numpy as jnp
import numpy as np

from bevodom_jax import config as config_lib
from bevodom_jax import correlation as correlation_lib
from bevodom_jax import geometry
from bevodom_jax import lss
from bevodom_jax import models
from bevodom_jax import poses
from bevodom_jax.eval import predict
from bevodom_jax.train import losses
from data_prep import kitti_layout
from data_prep import synthetic
from experiments.configs import kitti as presets


def texture_features(rgb: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
  """f32[H, W, 3]: intensity minus its Gaussian blur (sigma 3 px), Sobel x and y."""
  gray = cv2.cvtColor(cv2.resize(rgb, image_hw[::-1], interpolation=cv2.INTER_AREA),
                      cv2.COLOR_RGB2GRAY).astype(np.float32)
  return np.stack([gray - cv2.GaussianBlur(gray, (0, 0), 3), cv2.Sobel(gray, cv2.CV_32F, 1, 0),
                   cv2.Sobel(gray, cv2.CV_32F, 0, 1)], -1)


def pair_shift_errors(seq, lss_cfg, image_hw: tuple[int, int], stride: tuple[int, int],
                      max_shift: int, frame_step: int, every: int,
                      centre: bool = True) -> np.ndarray:
  """f64[P, 3]: per pair (argmax dx - GT dx, argmax dy - GT dy, GT dx), cells. `centre=False`
  correlates the map minus its mean over all cells (empty ones then hold -mean)."""
  height, width = image_hw
  K = np.asarray(geometry.resize_intrinsics(seq.K.astype(np.float32), seq.image_size[::-1],
                                            image_hw))[None]
  cam_to_ego = np.asarray(seq.cam_to_ego, np.float32)[None]
  h, w = geometry.feature_hw(image_hw, stride)
  if height % h or width % w:
    raise SystemExit(f"error: image {image_hw} is not a whole number of {stride} cells")
  prior = np.asarray(lss.ground_depth_prior(K, cam_to_ego, image_hw=image_hw, stride=stride,
                                            lss_cfg=lss_cfg))[0]  # [h, w, D]
  probs = jax.nn.softmax(jnp.asarray(prior), -1)[None]
  sees_ground = (prior.max(-1) > prior.min(-1))[..., None]  # rays that meet the road in range
  ego = seq.ego_poses()
  lift = jax.jit(lambda ctx: lss.lift_splat(
      jnp.concatenate([probs, probs]), ctx, jnp.asarray(np.concatenate([K, K])),
      jnp.asarray(np.concatenate([cam_to_ego, cam_to_ego])), image_hw=image_hw, stride=stride,
      lss_cfg=lss_cfg, halo=max_shift))
  rows = []
  for t in range(0, seq.num_frames - frame_step, every):
    maps = []
    for k in (t, t + frame_step):
      f = texture_features(kitti_layout.load_image_rgb(seq.image_paths[k]), image_hw)
      maps.append(f.reshape(h, height // h, w, width // w, 3).mean((1, 3)) * sees_ground)
    bev = lift(jnp.asarray(np.stack(maps)))  # [2, X + 2r, Y + 2r, 3]
    occupied = (jnp.abs(bev).sum(-1, keepdims=True) > 0).astype(jnp.float32)
    mean = (bev * occupied).sum((1, 2), keepdims=True) / jnp.maximum(occupied.sum((1, 2)), 1)[
        :, None, None]
    if centre:
      bev = (bev - mean) * occupied  # zero-mean where occupied, 0 where empty
    else:
      bev = bev - bev.mean((1, 2), keepdims=True)
    corr = np.asarray(correlation_lib.halo_correlation(bev[:1], bev[1:], max_shift))[0]
    valid = np.asarray(correlation_lib.halo_correlation(occupied[:1], occupied[1:], max_shift))[0]
    cells = valid.min(-1) > 0  # every shift of the window occupied in both frames
    flow = np.asarray(losses.flow_targets(jnp.asarray(_rel_3dof(ego, t, frame_step)),
                                          lss_cfg))[0][cells].mean(0)
    dx, dy = correlation_lib.displacements(max_shift)[int(np.argmax(corr[cells].sum(0)))]
    rows.append((dx - flow[0], dy - flow[1], flow[0]))
  return np.asarray(rows)


def _rel_3dof(ego: np.ndarray, t: int, step: int) -> np.ndarray:
  """f32[1, 3] (x, y, yaw) of T_{t+step<-t} = inv(E_{t+step}) E_t (the targets' convention)."""
  rel = poses.relative_pose(ego[t], ego[t + step], rigid=False)
  return poses.se3_to_3dof(rel)[None].astype(np.float32)


def model_shift_errors(seq, cfg, frame_step: int, every: int, seed: int = 0) -> np.ndarray:
  """f64[P, 3]: per pair (argmax of the summed correlation dx - GT dx, per-cell soft-argmax
  end-point error, GT dx), cells, of `cfg.model` at init with `seed`, on frames decoded as
  training decodes them (`predict.network_input`); cells whose whole window is occupied."""
  model = models.build_model(cfg.model)
  ego = seq.ego_poses()
  image_hw = tuple(cfg.data.image_hw)
  cam_to_ego = np.asarray(seq.cam_to_ego, np.float32)[None]

  def frame(k):
    image, K = predict.network_input(kitti_layout.load_image_rgb(seq.image_paths[k]), seq.K,
                                     image_hw, cfg.data.image_rows)
    return predict.normalize_image(image), K

  _, K = frame(0)
  K = K[None]
  variables = model.init({"params": jax.random.key(seed)},
                         np.zeros((1, 2, *image_hw, 3), np.float32), K, cam_to_ego, train=False)
  forward = jax.jit(lambda v, images: model.apply(v, images, K, cam_to_ego, train=False)[1])
  r = cfg.model.correlation.max_shift
  shifts = np.asarray(correlation_lib.displacements(r), np.float64)  # [K, 2] (dx, dy)
  rows = []
  for t in range(0, seq.num_frames - frame_step, every):
    images = np.stack([frame(t)[0], frame(t + frame_step)[0]])[None]
    aux = forward(variables, images)
    corr, valid = np.asarray(aux["corr"])[0], np.asarray(aux["corr_valid"])[0]
    cells = valid.min(-1) > 0
    if not cells.any():
      continue
    flow = np.asarray(losses.flow_targets(jnp.asarray(_rel_3dof(ego, t, frame_step)),
                                          cfg.model.lss))[0][cells]  # [N, 2]
    dx = shifts[int(np.argmax(corr[cells].sum(0))), 0]
    logits = corr[cells].astype(np.float64) / cfg.loss.flow_temperature
    probs = np.exp(logits - logits.max(-1, keepdims=True))
    probs /= probs.sum(-1, keepdims=True)
    epe = np.linalg.norm(probs @ shifts - flow, axis=-1).mean()
    rows.append((dx - flow[:, 0].mean(), epe, flow[:, 0].mean()))
  return np.asarray(rows)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--config", default="cpu", choices=presets.PRESETS,
                      help="preset whose BEV grid, crop and correlation radius are used")
  parser.add_argument("--kitti-root", default="", help="a KITTI-layout root (default: synthetic)")
  parser.add_argument("--sequence", default="07")
  parser.add_argument("--image-hw", default="", help="H,W (default: the preset's)")
  parser.add_argument("--row-strides", default="8,4,2", help="row strides to compare")
  parser.add_argument("--col-stride", type=int, default=8)
  parser.add_argument("--frame-step", type=int, default=2, help="pairs (t, t + step)")
  parser.add_argument("--every", type=int, default=9, help="one pair every N frames")
  parser.add_argument("--depth-sigma", type=float, default=0.3,
                      help="sigma (m) of the ground depth prior used as the depth")
  parser.add_argument("--no-centre", action="store_true",
                      help="subtract the mean over all cells instead (empty cells not 0)")
  parser.add_argument("--model", action="store_true",
                      help="score the preset's own network at init instead of hand-made features")
  parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                      help="config override (repeatable; with --model: the network scored)")
  parser.add_argument("--seed", type=int, default=0, help="init seed of --model")
  args = parser.parse_args(argv)
  cfg = presets.get_config(args.config)
  for item in args.overrides:
    try:
      cfg = config_lib.apply_overrides(cfg, [item])
    except (KeyError, ValueError) as e:
      print(f"error: --set {item}: {e}", file=sys.stderr)
      return 2
  image_hw = (tuple(int(v) for v in args.image_hw.split(",")) if args.image_hw
              else cfg.data.image_hw)
  root = args.kitti_root or cfg.data.synthetic_root
  if not args.kitti_root:
    synthetic.generate(root, [args.sequence])
  try:
    seq = kitti_layout.load_sequence(root, args.sequence, require_poses=True)
  except kitti_layout.KittiFormatError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.model:
    print(f"{root} sequence {args.sequence}: the `{args.config}` network at init (seed "
          f"{args.seed}), overrides {args.overrides or 'none'}; pairs (t, t + {args.frame_step}) "
          f"every {args.every} frames")
    e = model_shift_errors(seq, cfg, args.frame_step, args.every, args.seed)
    if not len(e):
      print("error: no pair has a fully occupied correlation window", file=sys.stderr)
      return 2
    print("| pairs | argmax of summed corr - GT, x (cells) | per-cell soft-argmax EPE (cells) | "
          f"mean-shift guess, x (cells) |\n|---|---|---|---|\n| {len(e)} | "
          f"{np.abs(e[:, 0]).mean():.2f} | {e[:, 1].mean():.2f} | "
          f"{np.abs(e[:, 2] - e[:, 2].mean()).mean():.2f} |")
    return 0
  # Ground depth as sharp as the bins allow: the probe asks about the geometry, not the depth.
  lss_cfg = dataclasses.replace(cfg.model.lss, depth_prior="ground",
                                depth_prior_sigma_m=args.depth_sigma)
  r = cfg.model.correlation.max_shift
  print(f"{root} sequence {args.sequence}, {image_hw[0]} x {image_hw[1]}, pairs (t, t + "
        f"{args.frame_step}) every {args.every} frames, {lss_cfg.cell_m} m cells, r = {r}, "
        f"depth sigma {args.depth_sigma} m, {'not ' if args.no_centre else ''}centred")
  print("| lift stride (rows, cols) | pairs | argmax - GT, x (cells) | y (cells) | mean-shift "
        "guess, x (cells) |\n|---|---|---|---|---|")
  for row_stride in (int(v) for v in args.row_strides.split(",")):
    e = pair_shift_errors(seq, lss_cfg, image_hw, (row_stride, args.col_stride), r,
                          args.frame_step, args.every, centre=not args.no_centre)
    print(f"| ({row_stride}, {args.col_stride}) | {len(e)} | {np.abs(e[:, 0]).mean():.2f} | "
          f"{np.abs(e[:, 1]).mean():.2f} | {np.abs(e[:, 2] - e[:, 2].mean()).mean():.2f} |",
          flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
