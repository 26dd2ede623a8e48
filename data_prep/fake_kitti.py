"""A small fake KITTI-odometry-layout folder: known poses, textured images, no real scene.

The tests build their datasets from it, and `python -m data_prep.kitti --benchmark` times the
input pipeline on a KITTI-size one when no `--kitti-root` is given.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from bevodom_jax import poses as poses_lib


def fake_ego_trajectory(num_frames: int, seed: int = 0) -> np.ndarray:
  """f64[N, 4, 4] ego poses: straight stretches (~1 m/frame), slow tight turns (0.3 m and
  6 deg per frame), a stop, plus small z / roll / pitch wobble (so 6-DoF != 3-DoF)."""
  rng = np.random.default_rng(seed)
  x = y = yaw = 0.0
  out = np.zeros((num_frames, 4, 4))
  phase = ["straight", "turn_left", "stop", "straight", "turn_right"]
  for i in range(num_frames):
    kind = phase[(i // 12) % len(phase)]
    step, dyaw = {"straight": (1.0, 0.0), "turn_left": (0.3, np.radians(6.0)),
                  "turn_right": (0.3, -np.radians(6.0)), "stop": (0.0, 0.0)}[kind]
    if i:
      step *= 1.0 + 0.1 * rng.standard_normal()
      yaw += dyaw
      x += step * np.cos(yaw)
      y += step * np.sin(yaw)
    roll, pitch, z = 0.01 * rng.standard_normal(3)
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(
        yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    out[i] = np.eye(4)
    out[i, :3, :3] = rz @ ry @ rx
    out[i, :3, 3] = (x, y, z)
  return out


def write_fake_layout(root: str, sequences: dict[str, int], image_size: tuple[int, int] = (160, 48),
                      seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
  """Writes `<root>/sequences/<name>/{image_2/*.png, calib.txt, times.txt}`, `<root>/poses/`.

  `sequences`: name -> number of frames; `image_size` (W, H). Images are a textured pattern
  shifted per frame (random content, not a rendering); poses `fake_ego_trajectory`.
  Returns the ground truth per sequence: `ego_poses f64[N, 4, 4]`, `K f64[3, 3]`, `t2 f64[3]`.
  """
  truth = {}
  w, h = image_size
  os.makedirs(os.path.join(root, "poses"), exist_ok=True)
  for k, (name, n) in enumerate(sorted(sequences.items())):
    rng = np.random.default_rng(seed + 1000 * k)
    sdir = os.path.join(root, "sequences", name)
    os.makedirs(os.path.join(sdir, "image_2"), exist_ok=True)
    f = 0.9 * w + 7 * k
    K = np.array([[f, 0, w / 2 - 0.3 + k], [0, f, h / 2 + 0.7], [0, 0, 1]])
    t2 = np.array([0.06, -0.0003, 0.0027])
    P2 = np.concatenate([K, (K @ t2)[:, None]], 1)
    P0 = np.concatenate([K, np.zeros((3, 1))], 1)
    with open(os.path.join(sdir, "calib.txt"), "w") as fh:
      for key, P in (("P0", P0), ("P1", P0), ("P2", P2), ("P3", P2)):
        fh.write(f"{key}: " + " ".join(f"{v:.12e}" for v in P.ravel()) + "\n")
      fh.write("Tr: " + " ".join(f"{v:.12e}" for v in np.eye(4)[:3].ravel()) + "\n")
    with open(os.path.join(sdir, "times.txt"), "w") as fh:
      fh.writelines(f"{0.1037 * i:.6e}\n" for i in range(n))
    ego = fake_ego_trajectory(n, seed + k)
    truth[name] = {"ego_poses": ego, "K": K, "t2": t2}
    cam0 = poses_lib.ego_to_cam0(ego, t2)  # inv(C) @ ego @ C @ [I | t2]
    np.savetxt(os.path.join(root, "poses", f"{name}.txt"), cam0[:, :3].reshape(n, 12), "%.12e")
    # Smooth texture plus fine noise (PNG sizes not far from real footage), moving per frame.
    big = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 4 * n, 3)), (0, 0), 3.0)
    big = np.clip(big * 3 - 255 + rng.normal(0, 12, big.shape), 0, 255).astype(np.uint8)
    for i in range(n):
      img = big[:, 4 * i:4 * i + w]
      cv2.imwrite(os.path.join(sdir, "image_2", f"{i:06d}.png"), img)
  return truth
