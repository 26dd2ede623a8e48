"""Host file helpers: atomic writes and a file's sha256.

Atomic: write under a temporary name in the target folder, then `os.replace`; a reader sees
either the old file or the complete new one, never a partial write. Host-only, standard library
only (no JAX, no TensorFlow).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, tmp_path: str | None = None, suffix: str = ".tmp",
                fsync: bool = False) -> Iterator[str]:
  """Yields a temporary file name to write; renames it onto `path` when the block ends normally.

  The target folder is created if needed. If the block raises, the temporary file is removed and
  `path` is left as it was.

  Args:
    path: the final file.
    tmp_path: the temporary name to use (for writers whose clean-up recognises their own
      leftovers, e.g. `<file>.tmp`); default: a fresh unique hidden name
      `.<basename>.XXXXXXXX<suffix>` in the same folder (`tempfile.mkstemp`, mode 0600).
    suffix: ending of the default temporary name (some writers pick the format by extension).
    fsync: flush the file to disk before the rename (survives a power cut, not just a crash).
  """
  path = os.fspath(path)
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  if tmp_path is None:
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".",
                               suffix=suffix)
    os.close(fd)
  else:
    tmp = os.fspath(tmp_path)
  try:
    yield tmp
    if fsync:
      with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def write_atomic(path: str | os.PathLike, data: bytes | str, *, encoding: str = "utf-8",
                 tmp_path: str | None = None, fsync: bool = False) -> None:
  """Writes `data` (bytes, or text encoded with `encoding`) to `path` atomically (`atomic_path`)."""
  raw = data.encode(encoding) if isinstance(data, str) else data
  with atomic_path(path, tmp_path=tmp_path, fsync=fsync) as tmp:
    with open(tmp, "wb") as f:
      f.write(raw)


def sha256_file(path: str | os.PathLike) -> str:
  """Hex sha256 of a file's bytes, read in 4 MiB blocks."""
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 22), b""):
      h.update(block)
  return h.hexdigest()
