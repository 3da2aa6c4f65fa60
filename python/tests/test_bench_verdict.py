"""The overhead bench's verdict can say no (python/benches/aln_overhead.py)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benches"))
from aln_overhead import verdict  # noqa: E402


def test_verdict_fails_a_sampler_over_the_target_in_any_round():
    assert verdict([0.009, 0.011, 0.010], 0.02) == "met"
    assert verdict([0.05, 0.04], 0.02) == "not met"
    assert verdict([0.01, 0.021], 0.02) == "not met"
