"""Process-0 metric writer: `metrics.jsonl` (one JSON line per logged step), TensorBoard
(tensorboardX, `<workdir>/tb/`) and a tqdm progress bar (loss, steps/s, ETA).

Every other process gets a writer with `enabled=False` that does nothing, so call sites need no
`if process_index == 0`.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Any

from tensorboardX import SummaryWriter
from tqdm import tqdm


class MetricWriter:
  """Appends `{"step": s, "time": t, <name>: value, ...}` lines to `<workdir>/metrics.jsonl`."""

  def __init__(self, workdir: str, *, enabled: bool = True, tensorboard: bool = True):
    self.enabled = enabled
    self.logged_compile = False
    self._last: dict[str, float] = {}
    self._bar = None
    self._tb = None
    self._file = None
    if not enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    self.path = os.path.join(workdir, "metrics.jsonl")
    # Line-buffered append: each record reaches the file whole, and a resumed run continues it.
    self._file = open(self.path, "a", buffering=1)
    if tensorboard:
      self._tb = SummaryWriter(os.path.join(workdir, "tb"))

  def write(self, step: int, scalars: dict[str, Any]) -> None:
    """Writes one record; non-finite values are written as JSON strings ("nan", "inf")."""
    if not self.enabled:
      return
    record: dict[str, Any] = {"step": int(step), "time": time.time()}
    for name, value in scalars.items():
      value = float(value)
      self._last[name] = value
      record[name] = value if math.isfinite(value) else str(value)
      if self._tb is not None:
        self._tb.add_scalar(name, value, int(step))
    self._file.write(json.dumps(record, sort_keys=True) + "\n")
    if self._tb is not None:
      self._tb.flush()

  def last_scalar(self, name: str) -> float | None:
    return self._last.get(name)

  # Progress bar ------------------------------------------------------------------------------

  def start_progress(self, total: int, initial: int = 0, *, enabled: bool = True) -> None:
    if not (self.enabled and enabled):
      return
    self._bar = tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True,
                     file=sys.stderr, mininterval=1.0, smoothing=0.1)

  def progress_update(self, n: int = 1) -> None:
    if self._bar is not None:
      self._bar.update(n)

  def progress_postfix(self, **values: float) -> None:
    if self._bar is not None:
      self._bar.set_postfix({k: f"{v:.4g}" for k, v in values.items()}, refresh=False)

  def close_progress(self) -> None:
    if self._bar is not None:
      self._bar.close()
      self._bar = None

  def close(self) -> None:
    self.close_progress()
    if self._tb is not None:
      self._tb.close()
      self._tb = None
    if self._file is not None:
      self._file.close()
      self._file = None


def read_metrics(workdir: str) -> list[dict[str, Any]]:
  """The records of `<workdir>/metrics.jsonl` (for tests and plots)."""
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]
