"""`python -m experiments.matchability`: bad input, the `--model` mode end to end."""

import os

from experiments import matchability

def test_matchability_names_a_missing_sequence(tmp_path, capsys):
  os.makedirs(tmp_path / "sequences")
  assert matchability.main(["--kitti-root", str(tmp_path), "--sequence", "07"]) == 2
  assert "missing sequence folder" in capsys.readouterr().err


def test_model_mode_scores_the_network_at_init(tmp_path, capsys):
  """`--model`: the preset's network at init (with --set overrides) on a tiny rendered world;
  a table row per run, and a bad override named."""
  from data_prep import synthetic
  root = str(tmp_path / "world")
  synthetic.generate(root, ["07"], frames=5, workers=1, progress=False, _image_size=(620, 188))
  args = ["--kitti-root", root, "--sequence", "07", "--every", "2", "--model",
          "--set", "data.image_hw=64,192", "--set", "model.encoder.lift_rows=4",
          "--set", "model.encoder.fine_highpass_sigma=3", "--set", "model.encoder.zero_init_head=true"]
  assert matchability.main(args) == 0
  out = capsys.readouterr().out
  assert "zero_init_head=true" in out
  row = out.strip().splitlines()[-1].split("|")
  assert int(row[1]) == 2 and all(float(v) >= 0 for v in row[2:5])
  assert matchability.main(args + ["--set", "model.encoder.nope=1"]) == 2
  assert "model.encoder.nope" in capsys.readouterr().err
