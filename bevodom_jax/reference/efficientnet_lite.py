"""NumPy twin of the EfficientNet-Lite0 trunk to stride 8, float64, reading the torch state dict
(OIHW kernels, `_blocks.{i}._expand_conv` ... key names) directly: no converter, no Flax.

Spec (TensorFlow's EfficientNet-Lite): input (rgb - 127) / 128 with rgb in [0, 255]; "SAME"
padding of an axis of n pixels for kernel k, stride s: total max((ceil(n / s) - 1) s + k - n, 0),
floor(total / 2) before, the rest after; BatchNorm in inference form with eps 1e-3; ReLU6;
MBConv = [1x1 expand BN ReLU6] depthwise BN ReLU6, 1x1 project BN, + input when the stride is 1
and the channels agree.
"""

from __future__ import annotations

import numpy as np

EPS = 1e-3
# (kernel, stride, expand ratio, out channels) of Lite0's first five blocks, from the paper's
# table (stages 1-3: k3 s1 e1 16, k3 s2 e6 24 x 2, k5 s2 e6 40 x 2).
BLOCKS = [(3, 1, 1, 16), (3, 2, 6, 24), (3, 1, 6, 24), (5, 2, 6, 40), (5, 1, 6, 40)]


def _pad_same(x: np.ndarray, k: int, s: int) -> np.ndarray:
  """x [H, W, C] padded TF-style for a k x k kernel of stride s."""
  pads = []
  for n in x.shape[:2]:
    out = (n + s - 1) // s
    total = max((out - 1) * s + k - n, 0)
    pads.append((total // 2, total - total // 2))
  return np.pad(x, (pads[0], pads[1], (0, 0)))


def conv2d(x: np.ndarray, w: np.ndarray, stride: int, groups: int = 1) -> np.ndarray:
  """x [H, W, Cin], torch weight w [Cout, Cin / groups, k, k] -> [ceil(H / s), ceil(W / s), Cout]."""
  cout, cin_g, k, _ = w.shape
  height, width, _ = x.shape
  xp = _pad_same(x, k, stride)
  oh, ow = (height + stride - 1) // stride, (width + stride - 1) // stride
  out = np.zeros((oh, ow, cout))
  cout_g = cout // groups
  for o in range(cout):
    g = o // cout_g
    for i in range(k):
      for j in range(k):
        patch = xp[i:i + stride * oh:stride, j:j + stride * ow:stride,
                   g * cin_g:(g + 1) * cin_g]  # [oh, ow, cin_g]
        out[:, :, o] += patch @ w[o, :, i, j]
  return out


def batch_norm(x: np.ndarray, state: dict, name: str) -> np.ndarray:
  mean, var = state[f"{name}.running_mean"], state[f"{name}.running_var"]
  return (x - mean) / np.sqrt(var + EPS) * state[f"{name}.weight"] + state[f"{name}.bias"]


def relu6(x: np.ndarray) -> np.ndarray:
  return np.minimum(np.maximum(x, 0.0), 6.0)


def trunk(rgb255: np.ndarray, state: dict) -> np.ndarray:
  """One image, RGB in [0, 255] `[H, W, 3]` -> the stride-8 features `[ceil(H / 8), ., 40]`."""
  st = {k: np.asarray(v, np.float64) for k, v in state.items()}
  x = (np.asarray(rgb255, np.float64) - 127.0) / 128.0
  x = relu6(batch_norm(conv2d(x, st["_conv_stem.weight"], 2), st, "_bn0"))
  for b, (k, s, e, out) in enumerate(BLOCKS):
    p = f"_blocks.{b}"
    inputs = x
    if e != 1:
      x = relu6(batch_norm(conv2d(x, st[f"{p}._expand_conv.weight"], 1), st, f"{p}._bn0"))
    x = relu6(batch_norm(conv2d(x, st[f"{p}._depthwise_conv.weight"], s, groups=x.shape[-1]),
                         st, f"{p}._bn1"))
    x = batch_norm(conv2d(x, st[f"{p}._project_conv.weight"], 1), st, f"{p}._bn2")
    if s == 1 and inputs.shape[-1] == out:
      x = x + inputs
  return x
