"""Stage 4, evaluation: a trained state -> per-pair poses -> trajectories, metrics, report.

Modules, in reading order:
- `inference`: the predict function (batch -> x, y, yaw of each pair), the periodic eval during
  training, loading a checkpoint.
- `classical`: the OpenCV monocular VO baseline.
- `metrics`: chaining, KITTI devkit RTE / RRE, ATE (SE(3) and Sim(3)), scale drift (NumPy).
- `trajectory_io`: KITTI and TUM pose files.
- `plots`: trajectory, scale-drift and learning-curve figures.
- `evaluation`: the whole run over the test sequences: files, `metrics.json`, `report.md`.
- `export`: a state's params as plain `.npy` files for inference elsewhere.
"""
