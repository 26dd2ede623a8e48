"""`python -m experiments.matchability`: bad input."""

import os

from experiments import matchability

def test_matchability_names_a_missing_sequence(tmp_path, capsys):
  os.makedirs(tmp_path / "sequences")
  assert matchability.main(["--kitti-root", str(tmp_path), "--sequence", "07"]) == 2
  assert "missing sequence folder" in capsys.readouterr().err
