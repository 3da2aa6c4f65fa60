"""The examples under examples/python/ run (few steps)."""

import re

from conftest import ROOT, run_python

EXAMPLES = ROOT / "examples" / "python"


def test_plain_training_loop_with_aln():
    out = run_python(
        [str(EXAMPLES / "train_dp_aln.py"), "--steps", "20", "--batch-size", "32", "--episodes", "6", "--eval-episodes", "1"]
    )
    assert "step     0" in out and "success" in out and "with the aln sampler after 20 steps" in out


def test_hvts_control_loop(checkpoint, tmp_path):
    out = run_python(
        [str(EXAMPLES / "hvts_control_loop.py"), "--checkpoint", str(checkpoint), "--episodes", "1",
         "--table", str(tmp_path / "schedule.toml")]
    )
    assert "DDPM + HVTS" in out and "DDPM-50 fixed" in out and (tmp_path / "schedule.toml").is_file()


def test_lerobot_example_loss_goes_down_and_pi_moves(reference_py):
    # λ = 1 (a weak entropy bonus): π should leave uniform within 100 steps
    out = run_python(
        [str(EXAMPLES / "lerobot_aln.py"), "--steps", "100", "--batch-size", "16", "--entropy-coef", "1.0",
         "--warmup-steps", "10"],
        pythonpath=reference_py,
    )
    m = re.search(r"loss: first 20 steps ([\d.]+), last 20 steps ([\d.]+); π entropy ([\d.]+) -> ([\d.]+)", out)
    assert m, out
    first, last, h0, h1 = map(float, m.groups())
    assert last < 0.7 * first, out
    assert h1 < h0 - 0.05, out
    assert "select_action -> (1, 3)" in out
