"""`python -m experiments.learning`: learning curves, held-out error against training minutes.

Each variant (a preset plus overrides) trains for the same wall-clock budget of training time
(evaluation pauses the clock) and is evaluated every `--eval-every` steps on held-out pairs:
consecutive evaluated frames of the held-out sequences, which are left out of training. Logged
beside the mean-motion predictor (the mean consecutive motion of the training sequences): per-pair
translation error (m), yaw error (deg) and |log2 scale error|.

  python -m experiments.learning --config cpu --minutes 10 --variant base --variant no-flow
  python -m experiments.learning --config cpu --minutes 5 --variant "lr3e-4:train.learning_rate=3e-4"

Outputs under `--out` (default runs/learning-<time>): `curves.jsonl` (one line per evaluation),
`learning.png` (translation error and log2 scale error vs minutes, one line per variant, the
mean-motion level dashed), `learning.md` (the table and the exact command).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import sys
import time
from typing import Any, Sequence

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from bevodom_jax import allocator  # noqa: E402  (sets XLA flags before JAX starts; no JAX import)

if __name__ == "__main__":
  allocator.reexec_with_tuned_malloc()  # glibc reads its malloc tunables at exec only

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bevodom_jax import config as config_lib  # noqa: E402
from bevodom_jax import io_utils  # noqa: E402
from bevodom_jax.data import input_pipeline  # noqa: E402
from bevodom_jax.eval import evaluation  # noqa: E402
from bevodom_jax.eval import inference  # noqa: E402
from bevodom_jax.eval import plots  # noqa: E402
from bevodom_jax.train import sharding as sharding_lib  # noqa: E402
from bevodom_jax.train import step as train_lib  # noqa: E402
from experiments import kitti as kitti_main  # noqa: E402
from experiments.configs import kitti as presets  # noqa: E402

# Named variants: overrides on top of the chosen preset. `--variant LABEL:key=v;key=v` adds others.
VARIANTS: dict[str, tuple[str, ...]] = {
    "base": (),  # the preset as it is
    "no-flow": ("loss.flow_weight=0",),
    "no-prior": ("model.lss.depth_prior=none",),
    "no-flow-no-prior": ("loss.flow_weight=0", "model.lss.depth_prior=none"),
    "flow-l2": ("model.correlation.feature_norm=l2", "model.correlation.normalize=false"),
    "batchnorm": ("model.norm=batch",),
    "pairs-both": ("data.pair_direction=both",),
    "flow-fit": ("model.decoder.readout=flow_fit", "model.decoder.refine=false"),
    # BEV-ODOM2's dense supervision instead of the cross-entropy on the correlation: a flow head
    # regressing every cell's shift, EPE at its weight 0.1; and the two together.
    "flow-head": ("loss.flow_weight=0", "model.decoder.flow_head=true",
                  "loss.flow_head_weight=0.1"),
    "flow-head-ce": ("model.decoder.flow_head=true", "loss.flow_head_weight=0.1"),
    "mlp": ("model.decoder.readout=mlp",),
    # The from-scratch prototype of issue 10 on top of the compact preset: conv stem, 32 log-spaced
    # depth bins over 2-40 m, no prior, pose loss only, uniform pairs up to 6 frames apart,
    # zero-padded correlation.
    "prototype": ("model.encoder.compact_stem=conv5", "model.lss.depth_spacing=log",
                  "model.lss.depth_log_bins=32", "model.lss.depth_max_m=40",
                  "model.lss.depth_prior=none", "loss.flow_weight=0", "data.rotation_prob=0",
                  "data.pair_max_frames=6", "model.correlation.halo=false"),
    "uniform-pairs": ("data.rotation_prob=0", "data.pair_max_frames=6"),
    # Lifted rows 2 px apart whose context starts as a fixed band-pass of the image (cell means
    # of image - blur) under a zero-initialised head, so the correlation follows the motion at
    # init (experiments.matchability --model); centred, L2-normalised BEV cells. Part of the
    # `cpu` preset since the fifth round (a no-op on it); `pre-band` undoes it.
    "band": ("model.encoder.lift_rows=4", "model.encoder.fine_highpass_sigma=3",
             "model.encoder.zero_init_head=true", "model.correlation.feature_norm=centre_l2"),
    "pre-band": ("model.encoder.lift_rows=1", "model.encoder.fine_highpass_sigma=0",
                 "model.encoder.zero_init_head=false", "model.correlation.feature_norm=none"),
    "no-mirror": ("data.mirror_prob=0",),
    "no-ema": ("train.ema_decay=0",),
    "rot-init-tiny": ("model.decoder.rotation_kernel_scale=0.0001",),
    # The schedule and evaluation before the sixth round: 0.5 x per 3,000 steps, no averaging
    # with the mirrored pairs.
    "lr-0.5-per-3000": ("train.lr_decay=0.5", "train.lr_decay_steps=3000"),
    "no-mirror-average": ("eval.mirror_average=false",),
    # Before the ninth round: one training pair per frame, turns not oversampled.
    "no-rotation-repeat": ("data.rotation_repeat=0",),
    "log-bins": ("model.lss.depth_spacing=log", "model.lss.depth_log_bins=32",
                 "model.lss.depth_max_m=40"),
    # Issue 13: the plain XLA ops (the same function, slower on CPU) and frame sharing.
    "lowering-xla": ("model.lowering=xla",),
    "chain-2": ("data.pair_chain_length=2", "data.rotation_repeat=0"),
    "chain-4": ("data.pair_chain_length=4", "data.rotation_repeat=0"),
}


def parse_variant(text: str) -> tuple[str, tuple[str, ...]]:
  if text in VARIANTS:
    return text, VARIANTS[text]
  label, sep, rest = text.partition(":")
  if not sep or not label:
    raise SystemExit(f"error: --variant {text!r}: not one of {sorted(VARIANTS)} and not "
                     "LABEL:key=value;key=value")
  return label, tuple(item.strip() for item in rest.split(";") if item.strip())


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m experiments.learning", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--config", default=presets.DEFAULT, choices=presets.PRESETS)
  p.add_argument("--minutes", type=float, default=0.0, help="training minutes per variant")
  p.add_argument("--replot", nargs="+", default=[], metavar="CURVES_JSONL",
                 help="only redraw the table and plot of earlier runs' curves.jsonl files into "
                      "--out (no training)")
  p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                 help="override applied to every variant (repeatable)")
  p.add_argument("--variant", action="append", default=[],
                 help=f"a named variant ({', '.join(VARIANTS)}) or LABEL:key=v;key=v "
                      "(repeatable; default: base)")
  p.add_argument("--kitti-root", default="", help="a KITTI-layout root (default: synthetic)")
  p.add_argument("--held-out", default="",
                 help="held-out sequences, comma-separated (default: the last training "
                      "sequence, removed from training)")
  p.add_argument("--eval-every", type=int, default=100, help="steps between evaluations")
  p.add_argument("--max-eval-pairs", type=int, default=200, help="held-out pairs per sequence")
  p.add_argument("--out", default="", help="output folder (default runs/learning-<time>)")
  return p.parse_args(argv)


def variant_config(args: argparse.Namespace, overrides: tuple[str, ...]) -> config_lib.Config:
  """The variant's config with the held-out split; its data prepared (the preset's whole set of
  sequences, so one TFRecord dataset serves every split)."""
  cfg = presets.get_config(args.config)
  extra = list(args.overrides) + list(overrides)
  if args.kitti_root:
    extra.append(f"data.kitti_root={args.kitti_root}")
  cfg, _ = kitti_main.prepare_data(config_lib.apply_overrides(cfg, extra))
  held = tuple(s for s in args.held_out.split(",") if s) or cfg.data.train_sequences[-1:]
  train_seqs = tuple(s for s in cfg.data.train_sequences if s not in held)
  if not train_seqs:
    raise SystemExit(f"error: --held-out {','.join(held)} leaves no training sequence")
  # Held-out sequences take the test sequences' place: they are built and evaluated, not trained.
  return config_lib.apply_overrides(cfg, [
      f"data.train_sequences={','.join(train_seqs)}", f"data.test_sequences={','.join(held)}"])


def held_out_pairs(cfg: config_lib.Config, max_pairs: int) -> list[dict[str, Any]]:
  """The held-out batches (decoded once, reused at every evaluation) and their GT."""
  out = []
  for seq in cfg.data.test_sequences:
    step = config_lib.eval_frame_step(cfg.data, seq)
    data = input_pipeline.eval_dataset(cfg.data.tfrecord_root, cfg.data, seq,
                                       batch_size=cfg.eval.batch_size, frame_step=step)
    batches, gt, count = [], [], 0
    for batch in data:
      keep = np.asarray(batch["mask"], bool)
      batches.append((batch, keep))
      gt.append(np.asarray(batch["rel_3dof"], np.float64)[keep])
      count += int(keep.sum())
      if count >= max_pairs:
        break
    mean = input_pipeline.mean_motion(cfg.data.tfrecord_root, cfg.data.train_sequences, step)
    gt = np.concatenate(gt)[:max_pairs]
    out.append({"sequence": seq, "batches": batches, "gt": gt,
                "mean_motion": evaluation.pair_errors(np.broadcast_to(mean, gt.shape), gt)})
  return out


def evaluate_held_out(cfg: config_lib.Config, state: Any, held: list[dict]) -> dict[str, float]:
  predict = inference.make_predict_fn(cfg, state)
  errors = {}
  for item in held:
    pred = np.concatenate([predict(b)[keep] for b, keep in item["batches"]])[:len(item["gt"])]
    for key, value in evaluation.pair_errors(pred, item["gt"]).items():
      if key != "pairs":
        errors[f"{item['sequence']}/{key}"] = value
  for key in ("trans_err_m", "yaw_err_deg", "log2_scale_err"):
    errors[key] = float(np.mean([errors[f"{i['sequence']}/{key}"] for i in held]))
  return errors


def run_variant(label: str, cfg: config_lib.Config, minutes: float, eval_every: int,
                max_pairs: int, log) -> list[dict[str, Any]]:
  mesh = sharding_lib.make_mesh(cfg.mesh)
  held = held_out_pairs(cfg, max_pairs)
  mean_level = {k: float(np.mean([h["mean_motion"][k] for h in held]))
                for k in ("trans_err_m", "yaw_err_deg", "log2_scale_err")}
  state = train_lib.create_train_state(cfg, mesh, jax.random.PRNGKey(cfg.train.seed))
  step_fn = train_lib.make_train_step(cfg, mesh)
  rng = jax.random.PRNGKey(cfg.train.seed + 1)
  stream = iter(input_pipeline.train_dataset(
      cfg.data.tfrecord_root, cfg.data, global_batch=cfg.train.batch_size, seed=cfg.train.seed))
  rows, terms = [], []
  trained_s, step = 0.0, 0
  wall0 = time.perf_counter()

  def record():
    errors = evaluate_held_out(cfg, state, held)
    train = {f"train/{k}": float(np.mean([t[k] for t in terms])) for k in (terms[0] if terms else {})
             if k not in ("finite", "lr")}
    row = {"variant": label, "step": step, "minutes": trained_s / 60.0,
           "wall_minutes": (time.perf_counter() - wall0) / 60.0,
           "train_loss": train.get("train/loss", float("nan")), **train,
           **errors, **{f"mean_motion/{k}": v for k, v in mean_level.items()}}
    rows.append(row)
    log(row)
    terms.clear()

  record()
  # The clock starts after the first step (its compile time is not learning time).
  state, _ = step_fn(state, sharding_lib.host_to_global(
      train_lib.select_batch(next(stream), train_lib.TRAIN_KEYS), mesh, cfg.train.batch_size), rng)
  step = 1
  while trained_s < 60.0 * minutes:
    t0 = time.perf_counter()
    batch = sharding_lib.host_to_global(train_lib.select_batch(next(stream), train_lib.TRAIN_KEYS),
                                        mesh, cfg.train.batch_size)
    state, metrics = step_fn(state, batch, rng)
    terms.append(jax.device_get(metrics))  # blocks: the clock measures finished steps
    trained_s += time.perf_counter() - t0
    step += 1
    if step % eval_every == 0:
      record()
  if step % eval_every:
    record()
  return rows


def write_outputs(out: str, rows: list[dict], command: str) -> None:
  variants = list(dict.fromkeys(r["variant"] for r in rows))
  series = {v: [r for r in rows if r["variant"] == v] for v in variants}
  plots.plot_learning_curves(os.path.join(out, "learning.png"), series)
  lines = ["# Learning curves", "", f"Command: `{command}`", "",
           "Held-out per-pair errors (consecutive evaluated frames of the held-out sequences, "
           "no scale alignment) against training minutes; `mean motion` is the mean-motion "
           "predictor on the same pairs.", "",
           "| variant | step | minutes | train loss | trans err (m) | mean motion (m) | "
           "yaw err (deg) | mean motion (deg) | log2 scale err | mean motion |",
           "|---|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    lines.append(
        f"| {r['variant']} | {r['step']} | {r['minutes']:.1f} | {r['train_loss']:.3f} | "
        f"{r['trans_err_m']:.3f} | {r['mean_motion/trans_err_m']:.3f} | {r['yaw_err_deg']:.2f} | "
        f"{r['mean_motion/yaw_err_deg']:.2f} | {r['log2_scale_err']:.3f} | "
        f"{r['mean_motion/log2_scale_err']:.3f} |")
  io_utils.write_atomic(os.path.join(out, "learning.md"), "\n".join(lines) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
  args = parse_args(argv)
  command = "python -m experiments.learning " + " ".join(
      shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
  if args.replot:
    if not args.out:
      raise SystemExit("error: --replot needs --out")
    rows = []
    for path in args.replot:
      try:
        with open(path) as f:
          rows += [json.loads(line) for line in f if line.strip()]
      except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"error: --replot {path}: {e}") from None
    os.makedirs(args.out, exist_ok=True)
    write_outputs(args.out, rows, command)
    print(f"wrote {args.out}/learning.md, learning.png")
    return 0
  if args.minutes <= 0 or args.eval_every < 1:
    raise SystemExit("error: --minutes must be > 0 and --eval-every >= 1")
  variants = [parse_variant(v) for v in (args.variant or ["base"])]
  out = args.out or os.path.join(
      "runs", "learning-" + datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
  os.makedirs(out, exist_ok=True)
  rows: list[dict] = []
  with open(os.path.join(out, "curves.jsonl"), "a") as log_file:
    def log(row):
      log_file.write(json.dumps(row) + "\n")
      log_file.flush()
      print(f"[{row['variant']}] step {row['step']:5d} {row['minutes']:5.1f} min  "
            f"trans {row['trans_err_m']:.3f} m (mean motion {row['mean_motion/trans_err_m']:.3f})"
            f"  yaw {row['yaw_err_deg']:.2f} deg  log2 {row['log2_scale_err']:.3f}  | train: "
            + "  ".join(f"{k[6:]} {v:.3g}" for k, v in row.items() if k.startswith("train/")),
            flush=True)

    for label, overrides in variants:
      try:
        cfg = variant_config(args, overrides)
      except (ValueError, kitti_main.UsageError) as e:
        raise SystemExit(f"error: variant {label}: {e}") from None
      rows += run_variant(label, cfg, args.minutes, args.eval_every, args.max_eval_pairs, log)
      write_outputs(out, rows, command)
  print(f"wrote {out}/learning.md, learning.png, curves.jsonl")
  return 0


if __name__ == "__main__":
  sys.exit(main())
