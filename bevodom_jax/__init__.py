"""bevodom_jax: BEV-ODOM (metric-scale monocular visual odometry through a BEV) in JAX/Flax.

Image -> trajectory, one file per step (each folder is one stage; read them in this order):

  KITTI-layout folder -> TFRecords    data_prep/kitti.py (reader: data_prep/kitti_layout.py)
  record layout, manifest             bevodom_jax/data/example_spec.py
  TFRecords -> batches of pairs       bevodom_jax/data/input_pipeline.py
  image -> depth bins, context        bevodom_jax/models/ (resnet, fpn, depth_net or compact)
  pixels -> rays -> BEV cells         bevodom_jax/geometry.py
  lift-splat into the BEV             bevodom_jax/lss.py
  correlation of the two BEVs         bevodom_jax/correlation.py
  correlation -> relative pose        bevodom_jax/models/pose_decoder.py (or models/flow_fit.py)
  the model's wiring of those steps   bevodom_jax/models/bevodom.py
  loss                                bevodom_jax/train/losses.py
  train step, training loop           bevodom_jax/train/step.py, bevodom_jax/train/loop.py
  state -> per-pair poses             bevodom_jax/eval/inference.py
  a model on a stream of frames       bevodom_jax/eval/predict.py (`python -m experiments.predict`)
  pairs -> trajectory (chaining)      bevodom_jax/poses.py (`chain_relative`)
  trajectory -> metrics, report       bevodom_jax/eval/metrics.py, bevodom_jax/eval/evaluation.py

Shared by every stage: `config` (the config schema), `poses` (rig, yaw, SE(2)/SE(3), relative
motion), `geometry`, `io_utils` (atomic writes), `lowering` (how a few ops are written per
backend, `model.lowering`), `allocator` (the glibc malloc tunables the commands re-execute
with). `bevodom_jax/reference/` holds the NumPy twins the tests compare against;
`bevodom_jax/bench/` the benchmark. Entry points: `python -m
experiments.kitti` (end to end), `python -m experiments.predict` (a trained model on frames),
`python -m experiments.benchmark`, `python -m data_prep.kitti`.

Importing this package never imports TensorFlow; `bevodom_jax.data.input_pipeline` does, lazily.
"""

import os as _os
import sys as _sys

# XLA's CPU YNNPACK fusion miscompiles broadcast-multiply-reduce-mask expressions of the kind the
# correlation and the model build (jax 0.10.2: wrong values under jit, right eagerly; see DESIGN.md
# "Known backend bugs"). Keep only its single-dot kind (no elementwise or reduce fusions; the
# train step 1.09 x faster than with none, DESIGN.md) unless the user set the flag; CPU only.
YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
YNN_FUSION_TYPES = "individual_dot"
if "jax" not in _sys.modules and YNN_FLAG not in _os.environ.get("XLA_FLAGS", ""):
  _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + YNN_FLAG
                              + YNN_FUSION_TYPES).strip()

__version__ = "0.1.0"
