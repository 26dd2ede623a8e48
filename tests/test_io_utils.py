"""bevodom_jax.io_utils: atomic writes."""

import os

import pytest

from bevodom_jax import io_utils


def test_write_atomic_creates_replaces_and_leaves_no_temp(tmp_path):
  path = tmp_path / "sub" / "dir" / "a.txt"  # missing folders are created
  io_utils.write_atomic(path, "one\n")
  assert path.read_text() == "one\n"
  io_utils.write_atomic(path, b"\x00two", fsync=True)
  assert path.read_bytes() == b"\x00two"
  assert os.listdir(path.parent) == ["a.txt"]
  with pytest.raises(UnicodeEncodeError):
    io_utils.write_atomic(path, "caf\u00e9", encoding="ascii")
  assert path.read_bytes() == b"\x00two" and os.listdir(path.parent) == ["a.txt"]


def test_atomic_path_failure_keeps_the_old_file_and_removes_the_temp(tmp_path):
  path = tmp_path / "b.json"
  path.write_text("old")
  with pytest.raises(RuntimeError):
    with io_utils.atomic_path(path) as tmp:
      assert os.path.dirname(tmp) == str(tmp_path) and tmp != str(path)
      with open(tmp, "w") as f:
        f.write("half")
      raise RuntimeError("killed mid-write")
  assert path.read_text() == "old"
  assert os.listdir(tmp_path) == ["b.json"]


def test_atomic_path_fixed_temp_name_and_suffix(tmp_path):
  path = tmp_path / "c.bin"
  with io_utils.atomic_path(path, tmp_path=str(path) + ".tmp", fsync=True) as tmp:
    assert tmp == str(path) + ".tmp"
    with open(tmp, "wb") as f:
      f.write(b"data")
    assert not path.exists()  # renamed only when the block ends
  assert path.read_bytes() == b"data" and sorted(os.listdir(tmp_path)) == ["c.bin"]
  with io_utils.atomic_path(tmp_path / "d.png", suffix=".png") as tmp:
    assert tmp.endswith(".png") and os.path.basename(tmp).startswith(".d.png.")
    open(tmp, "wb").close()
  assert (tmp_path / "d.png").exists()
