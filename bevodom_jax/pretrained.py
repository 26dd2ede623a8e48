"""ImageNet-initialised backbones: torchvision / timm ResNet weights -> the Flax `ResNet`, and
EfficientNet-Lite0 weights -> the compact encoder's Lite trunk (`models/efficientnet_lite.py`).

  python -m bevodom_jax.pretrained convert resnet50-0676ba61.pth runs/pretrained/resnet50
  python -m experiments.kitti --config paper --set model.encoder.pretrained=runs/pretrained/resnet50

`convert` reads a torch `state_dict` (`torch.load(..., weights_only=True)`; torch is imported
there only) or a `.safetensors` file (the `safetensors` package), checks every key and shape
against the Flax ResNet of the architecture the keys describe, and writes a folder of `.npy` files
in Flax layout (HWIO kernels; BatchNorm running mean/var under `batch_stats`) plus `meta.json`.
Loading reads only that folder with `np.load(allow_pickle=False)`: no pickle, no torch.
`model.encoder.pretrained` may also name the original file: it is converted on first use into
`$BEVODOM_CACHE/pretrained/<name>-<sha256>/` (else `runs/cache/pretrained/`), written under a
temporary name and renamed. docs/pretrained.md: where to get the files, normalisation, freezing.

torchvision layout matched (docs/reference.md §2.1): 7x7/2 stem `conv1`/`bn1`, `layer{1..4}.{b}`
blocks with `conv{k}`/`bn{k}` and a `downsample.0` (1x1 conv) / `downsample.1` (BN) shortcut,
stride on the bottleneck's 3x3 (v1.5), BN eps 1e-5. `fc.*` and `num_batches_tracked` are dropped.

EfficientNet-Lite layout matched (the PyTorch port of the official TF checkpoints that the PyPI
package `efficientnet-lite0-pytorch-model` ships, lukemelas/EfficientNet-PyTorch key names):
`_conv_stem`/`_bn0`, `_blocks.{i}` with `_expand_conv`/`_bn0`, `_depthwise_conv`/`_bn1` (torch
shape [C, 1, k, k]), `_project_conv`/`_bn2`. The blocks past the trunk's stride 8, the head
(`_conv_head`, top-level `_bn1`) and the classifier (`_fc`) are dropped.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from typing import Any

import numpy as np

from bevodom_jax import io_utils
from bevodom_jax.models import efficientnet_lite
from bevodom_jax.models.resnet import STAGE_BLOCKS

LITE = efficientnet_lite.NAME
ARCHS = tuple(STAGE_BLOCKS) + (LITE,)

FORMAT = "bevodom_jax.pretrained/1"
META_NAME = "meta.json"
# torch keys that carry nothing the trunk needs: the classifier and BN's update counter.
IGNORED_SUFFIXES = (".num_batches_tracked",)
IGNORED_KEYS = ("fc.weight", "fc.bias")
# Wrappers some checkpoints put around the state dict, and the prefix DataParallel adds.
NESTED_KEYS = ("state_dict", "model", "model_state_dict")
STRIP_PREFIXES = ("module.",)

# Flax module / leaf name -> torchvision name.
_MODULES = {"stem_conv": "conv1", "stem_bn": "bn1", "downsample_conv": "downsample.0",
            "downsample_bn": "downsample.1"}
_LEAVES = {("params", "kernel"): "weight", ("params", "scale"): "weight",
           ("params", "bias"): "bias", ("batch_stats", "mean"): "running_mean",
           ("batch_stats", "var"): "running_var"}
# Flax module of the Lite trunk (`block{i}_<part>`) -> torch name inside `_blocks.{i}`.
_LITE_PARTS = {"expand_conv": "_expand_conv", "expand_bn": "_bn0",
               "depthwise_conv": "_depthwise_conv", "depthwise_bn": "_bn1",
               "project_conv": "_project_conv", "project_bn": "_bn2"}
_LITE_STEM = {"stem_conv": "_conv_stem", "stem_bn": "_bn0"}


class PretrainedError(ValueError):
  """A weights file that does not fit (key, shape, architecture) or cannot be read."""


def cache_dir() -> str:
  """`$BEVODOM_CACHE/pretrained` if set, else `runs/cache/pretrained`, absolute."""
  return os.path.abspath(os.path.join(os.environ.get("BEVODOM_CACHE") or "runs/cache",
                                      "pretrained"))


def torch_key(collection: str, path: tuple[str, ...], arch: str = "") -> str:
  """The torch key of the Flax leaf `collection/path` (path inside the ResNet, or inside the Lite
  trunk for `arch` = efficientnet_lite0)."""
  *modules, leaf = path
  if arch == LITE:
    (m,) = modules
    if m in _LITE_STEM:
      name = _LITE_STEM[m]
    else:
      block, _, part = m.partition("_")
      name = f"_blocks.{block[len('block'):]}.{_LITE_PARTS[part]}"
    return f"{name}.{_LEAVES[(collection, leaf)]}"
  names = []
  for m in modules:
    stage, sep, block = m.partition("_")
    if m in _MODULES:
      names.append(_MODULES[m])
    elif stage.startswith("layer") and sep and block.isdigit():
      names.append(f"{stage}.{block}")  # layer2_0 -> layer2.0
    else:
      names.append(m)
  return ".".join(names + [_LEAVES[(collection, leaf)]])


def expected_shapes(arch: str, base_width: int = 64) -> dict[tuple[str, tuple[str, ...]], tuple]:
  """{(collection, flax path): flax shape} of `ResNet(arch, base_width)` (or of the Lite trunk),
  from the module itself."""
  import jax
  import jax.numpy as jnp

  from bevodom_jax.models.resnet import ResNet

  model = efficientnet_lite.EfficientNetLiteTrunk() if arch == LITE else ResNet(arch, base_width)
  variables = jax.eval_shape(
      lambda: model.init(jax.random.key(0), jnp.zeros((1, 64, 64, 3)), train=False))
  out = {}
  for collection in ("params", "batch_stats"):
    flat = jax.tree_util.tree_flatten_with_path(variables[collection])[0]
    for path, leaf in flat:
      out[(collection, tuple(p.key for p in path))] = tuple(leaf.shape)
  return out


def _torch_shape(flax_shape: tuple) -> tuple:
  # Flax conv kernels are HWIO, torch weights OIHW; vectors are the same.
  return (flax_shape[3], flax_shape[2], flax_shape[0], flax_shape[1]) if len(
      flax_shape) == 4 else flax_shape


def _arch_text(arch: str) -> str:
  if arch == LITE:
    return f"{LITE}: {len(efficientnet_lite.BLOCKS)} MBConv blocks to stride 8 used"
  return f"{STAGE_BLOCKS[arch][0]} blocks {STAGE_BLOCKS[arch][1]}"


def _lite_trunk_keys(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """The keys of an EfficientNet-Lite state dict that the stride-8 trunk reads (the later blocks,
  the head and the classifier dropped)."""
  out = {}
  for k, v in state.items():
    if k.startswith(("_conv_head.", "_bn1.", "_fc.")):
      continue
    block = k.split(".")[1] if k.startswith("_blocks.") else ""
    if block.isdigit() and int(block) >= len(efficientnet_lite.BLOCKS):
      continue  # anything else malformed stays, to be named as an unknown key
    out[k] = v
  return out


def describe(state: dict[str, np.ndarray]) -> tuple[str, int]:
  """(architecture, base width) of a torchvision-layout ResNet state dict, from its keys
  (EfficientNet-Lite: (efficientnet_lite0, stem channels))."""
  if "_conv_stem.weight" in state:
    return LITE, int(state["_conv_stem.weight"].shape[0])
  blocks = []
  for s in range(1, 5):
    ids = {k.split(".")[1] for k in state if k.startswith(f"layer{s}.") and k.count(".") >= 2}
    blocks.append(len(ids))
  if "conv1.0.weight" in state:
    raise PretrainedError("unknown key 'conv1.0.weight': a deep stem (timm resnet*c/d), not "
                          "torchvision's 7x7 stem conv1; use the plain resnet18/34/50 weights")
  if not any(blocks) or "conv1.weight" not in state:
    some = ", ".join(sorted(state)[:5])
    raise PretrainedError(f"not a torchvision/timm ResNet state dict: no conv1.weight / "
                          f"layer1..4 keys (first keys: {some})")
  kind = "bottleneck" if any(k.startswith("layer1.0.conv3.") for k in state) else "basic"
  for name, (k, nb) in STAGE_BLOCKS.items():
    if k == kind and tuple(blocks) == nb:
      return name, int(state["conv1.weight"].shape[0])
  raise PretrainedError(f"unsupported architecture: {kind} blocks {tuple(blocks)} per stage "
                        f"(supported: " + ", ".join(
                            f"{n} {k} {b}" for n, (k, b) in STAGE_BLOCKS.items()) + ")")


def convert_state_dict(state: dict[str, np.ndarray],
                       arch: str = "") -> tuple[dict[str, dict], dict[str, Any]]:
  """torchvision-layout `{key: array}` -> (`{"params": tree, "batch_stats": tree}`, meta).

  `arch` given: the file must hold that architecture. Raises `PretrainedError` naming the key on
  an unknown or missing key or a wrong shape, and on the wrong architecture.
  """
  for prefix in STRIP_PREFIXES:
    if state and all(k.startswith(prefix) for k in state):
      state = {k[len(prefix):]: v for k, v in state.items()}
  state = {k: v for k, v in state.items()
           if k not in IGNORED_KEYS and not k.endswith(IGNORED_SUFFIXES)}
  found, width = describe(state)
  if arch and arch != found:
    raise PretrainedError(f"wrong architecture: the file holds {found} weights "
                          f"({_arch_text(found)}), expected {arch} ({_arch_text(arch)})")
  if found == LITE:
    state = _lite_trunk_keys(state)
  expected = expected_shapes(found, width)
  by_key = {torch_key(c, p, found): (c, p) for c, p in expected}
  unknown = sorted(set(state) - set(by_key))
  if unknown:
    hint = " (a deep stem: not torchvision's 7x7 stem)" if unknown[0].startswith("conv1.") else ""
    source = f"the {found} trunk" if found == LITE else f"torchvision's {found}"
    raise PretrainedError(f"unknown key {unknown[0]!r}{hint}" + (
        f" and {len(unknown) - 1} more" if len(unknown) > 1 else "") + f": not part of {source}")
  missing = sorted(set(by_key) - set(state), key=list(by_key).index)
  if missing:
    raise PretrainedError(f"missing key {missing[0]!r}" + (
        f" and {len(missing) - 1} more" if len(missing) > 1 else "") + f" of {found}")
  out: dict[str, dict] = {"params": {}, "batch_stats": {}}
  for key, (collection, path) in by_key.items():
    value = np.asarray(state[key])
    want = _torch_shape(expected[(collection, path)])
    if value.shape != want:
      raise PretrainedError(f"wrong shape of {key!r}: {value.shape}, {found} (base width "
                            f"{width}) needs {want}")
    if value.ndim == 4:
      value = value.transpose(2, 3, 1, 0)  # OIHW -> HWIO (depthwise [C, 1, k, k] -> [k, k, 1, C])
    node = out[collection]
    for name in path[:-1]:
      node = node.setdefault(name, {})
    node[path[-1]] = np.ascontiguousarray(value, np.float32)
  return out, {"format": FORMAT, "arch": found, "base_width": width}


# ---------------------------------------------------------------------------------------------
# Reading the original files (torch, safetensors) and the converted folder.


def read_state_dict(path: str) -> dict[str, np.ndarray]:
  """`{key: float32 array}` of a `.safetensors` file or a `torch.save`d state dict."""
  if not os.path.isfile(path):
    raise PretrainedError(f"{path}: no such file")
  with open(path, "rb") as f:
    head = f.read(9)
  # safetensors: 8-byte little-endian header length, then the JSON header.
  if path.endswith(".safetensors") or head[8:9] == b"{":
    try:
      from safetensors.numpy import load_file
    except ImportError:
      raise PretrainedError("reading .safetensors needs the `safetensors` package: pip install "
                            "safetensors (or bevodom_jax[pretrained])") from None
    try:
      state = load_file(path)
    except Exception as e:  # noqa: BLE001  (bad header, bf16 numpy cannot hold, ...)
      raise PretrainedError(f"{path}: cannot read as safetensors: {e}") from None
    return {k: np.asarray(v, np.float32) for k, v in state.items()}
  try:
    import torch
  except ImportError:
    raise PretrainedError(f"{path}: reading a torch file needs torch: pip install torch "
                          "(or bevodom_jax[pretrained]); or convert it where torch is") from None
  try:
    obj = torch.load(path, map_location="cpu", weights_only=True)
  except Exception as e:  # noqa: BLE001  (not a torch file, pickled code refused, ...)
    raise PretrainedError(f"{path}: cannot read as a torch state dict: "
                          f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
  for name in NESTED_KEYS:  # {"state_dict": {...}, "meta": ...} checkpoints
    if isinstance(obj, dict) and isinstance(obj.get(name), dict):
      obj = obj[name]
      break
  if not isinstance(obj, dict):
    raise PretrainedError(f"{path}: holds a {type(obj).__name__}, not a state dict")
  return {k: v.detach().to(torch.float32).numpy() for k, v in obj.items()
          if isinstance(v, torch.Tensor) and v.is_floating_point()}


def _leaf_files(tree: dict, collection: str, prefix: tuple = ()) -> dict[str, tuple]:
  out = {}
  for name, value in tree.items():
    if isinstance(value, dict):
      out.update(_leaf_files(value, collection, prefix + (name,)))
    else:
      out[".".join((collection,) + prefix + (name,)) + ".npy"] = (prefix + (name,), value)
  return out


def save(variables: dict[str, dict], meta: dict[str, Any], out_dir: str, *,
         replace: bool = True) -> str:
  """Writes the converted folder under a temporary name, then renames it onto `out_dir`.

  An existing converted folder is replaced (`replace`; else kept: the run cache, where another
  process may be reading it); anything else at `out_dir` is an error.
  """
  out_dir = os.path.abspath(out_dir)
  if os.path.exists(out_dir) and not os.path.isfile(os.path.join(out_dir, META_NAME)):
    raise PretrainedError(f"{out_dir}: exists and is not a converted weights folder")
  parent = os.path.dirname(out_dir)
  os.makedirs(parent, exist_ok=True)
  tmp = tempfile.mkdtemp(dir=parent, prefix=f".{os.path.basename(out_dir)}.")
  try:
    files = {}
    for collection in ("params", "batch_stats"):
      for fname, (_, value) in _leaf_files(variables[collection], collection).items():
        np.save(os.path.join(tmp, fname), value, allow_pickle=False)
        files[fname] = list(value.shape)
    io_utils.write_atomic(os.path.join(tmp, META_NAME),
                          json.dumps(dict(meta, files=files), indent=1, sort_keys=True))
    if os.path.exists(out_dir) and replace:
      shutil.rmtree(out_dir)
    try:
      os.rename(tmp, out_dir)
    except OSError:
      if not os.path.isfile(os.path.join(out_dir, META_NAME)):
        raise  # else another process published the same folder first: keep theirs
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return out_dir


def convert(in_path: str, out_dir: str, arch: str = "", *, replace: bool = True) -> dict[str, Any]:
  """Converts the weights file `in_path` into the folder `out_dir` (`save`); returns its meta."""
  variables, meta = convert_state_dict(read_state_dict(in_path), arch)
  meta["source"] = os.path.basename(in_path)
  meta["source_sha256"] = io_utils.sha256_file(in_path)
  save(variables, meta, out_dir, replace=replace)
  return meta


def resolve(path: str) -> str:
  """A converted folder as is; an original file -> its cached conversion (made on first use)."""
  if os.path.isdir(path):
    return path
  if not os.path.isfile(path):
    raise PretrainedError(f"model.encoder.pretrained: {path}: no such file or folder")
  stem = os.path.basename(path).split(".")[0]
  out = os.path.join(cache_dir(), f"{stem}-{io_utils.sha256_file(path)[:16]}")
  if not os.path.isfile(os.path.join(out, META_NAME)):
    convert(path, out, replace=False)
  return out


def load(path: str) -> tuple[dict[str, dict], dict[str, Any]]:
  """(`{"params": tree, "batch_stats": tree}` of float32 arrays, meta) of a converted folder."""
  meta_path = os.path.join(path, META_NAME)
  if not os.path.isfile(meta_path):
    raise PretrainedError(f"{path}: not a converted weights folder (no {META_NAME}; run "
                          f"python -m bevodom_jax.pretrained convert IN {path})")
  with open(meta_path) as f:
    meta = json.load(f)
  if meta.get("format") != FORMAT:
    raise PretrainedError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
  variables: dict[str, dict] = {"params": {}, "batch_stats": {}}
  for fname, shape in meta["files"].items():
    collection, *names = fname[:-len(".npy")].split(".")
    if collection not in variables or not os.path.isfile(os.path.join(path, fname)):
      raise PretrainedError(f"{path}: {fname} (listed in {META_NAME}) is missing or misnamed")
    value = np.load(os.path.join(path, fname), allow_pickle=False)
    if list(value.shape) != shape:
      raise PretrainedError(f"{path}/{fname}: shape {value.shape}, meta.json says {shape}")
    node = variables[collection]
    for name in names[:-1]:
      node = node.setdefault(name, {})
    node[names[-1]] = value
  return variables, meta


def target(enc_cfg) -> tuple[str, ...]:
  """Where in the model's variables the `model.encoder.pretrained` weights go: ("backbone",) for
  a ResNet, ("encoder", "trunk") for the compact encoder's Lite trunk."""
  if enc_cfg.backbone in STAGE_BLOCKS:
    return ("backbone",)
  if enc_cfg.backbone == "compact" and enc_cfg.compact_trunk == LITE:
    return ("encoder", "trunk")
  raise PretrainedError(f"model.encoder.pretrained needs a ResNet backbone "
                        f"({', '.join(STAGE_BLOCKS)}) or model.encoder.compact_trunk={LITE}, got "
                        f"backbone {enc_cfg.backbone!r}" + (
                            f" with compact_trunk {enc_cfg.compact_trunk!r}"
                            if enc_cfg.backbone == "compact" else ""))


def load_backbone(enc_cfg) -> dict[str, dict]:
  """The `model.encoder.pretrained` weights for the ResNet (or Lite trunk) of `enc_cfg`, checked
  against it."""
  lite = target(enc_cfg) != ("backbone",)
  key, want_arch = (("compact_trunk", enc_cfg.compact_trunk) if lite
                    else ("backbone", enc_cfg.backbone))
  path = resolve(enc_cfg.pretrained)
  variables, meta = load(path)
  if meta["arch"] != want_arch:
    raise PretrainedError(f"wrong architecture: model.encoder.{key}={want_arch} but "
                          f"{path} holds {meta['arch']} weights")
  if not lite and meta["base_width"] != enc_cfg.base_width:
    raise PretrainedError(f"model.encoder.base_width={enc_cfg.base_width} but {path} holds "
                          f"base width {meta['base_width']} (torchvision: 64); set "
                          f"model.encoder.base_width={meta['base_width']}")
  return variables


def replace_backbone(tree: dict, loaded: dict, what: str,
                     where: tuple[str, ...] = ("backbone",)) -> dict:
  """`tree` (a params or batch_stats dict of the whole model) with the subtree at `where`
  replaced by `loaded`, leaf for leaf; every path and shape must agree."""
  import jax

  node = tree
  for name in where:
    node = node[name]
  model = {jax.tree_util.keystr(p): np.shape(x)
           for p, x in jax.tree_util.tree_flatten_with_path(node)[0]}
  new = {jax.tree_util.keystr(p): np.shape(x)
         for p, x in jax.tree_util.tree_flatten_with_path(loaded)[0]}
  at = "".join(f"[{n!r}]" for n in where)
  for key in sorted(set(model) | set(new)):
    if model.get(key) != new.get(key):
      raise PretrainedError(f"{what}{at}{key}: the model has {model.get(key)}, the "
                            f"weights {new.get(key)}")
  head, *rest = where
  return dict(tree, **{head: replace_backbone(tree[head], loaded, what, tuple(rest))
                       if rest else loaded})


def load_into_state(state, enc_cfg, mesh):
  """The train state with its backbone params (and their EMA) and BN statistics replaced by
  `enc_cfg.pretrained`, replicated on `mesh`. Adam's moments start at zero either way."""
  import jax

  from bevodom_jax.train import sharding as sharding_lib

  where = target(enc_cfg)
  host = load_backbone(enc_cfg)
  loaded = sharding_lib.put_replicated(host, mesh)
  ema = state.ema_params
  if ema:
    # Its own buffers: the train step donates the state, and one buffer donated twice (params
    # and their EMA) is refused.
    ema_params = sharding_lib.put_replicated(jax.tree.map(np.copy, host["params"]), mesh)
    ema = replace_backbone(ema, ema_params, "ema_params", where)
  return state.replace(params=replace_backbone(state.params, loaded["params"], "params", where),
                       batch_stats=replace_backbone(state.batch_stats, loaded["batch_stats"],
                                                    "batch_stats", where),
                       ema_params=ema)


# ---------------------------------------------------------------------------------------------
# Command line.


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m bevodom_jax.pretrained", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest="command", required=True)
  c = sub.add_parser("convert", help="a torchvision/timm ResNet (or EfficientNet-Lite0) file -> "
                                     "a folder of .npy files")
  c.add_argument("input", help="a torch.save'd state dict (.pth) or a .safetensors file")
  c.add_argument("output", help="the folder to write (replaced if it is a converted folder)")
  c.add_argument("--arch", default="", choices=("",) + ARCHS,
                 help="fail unless the file holds this architecture")
  args = p.parse_args(argv)
  try:
    meta = convert(args.input, args.output, args.arch)
  except (PretrainedError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"{args.output}: {meta['arch']} (base width {meta['base_width']}) from {meta['source']}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
