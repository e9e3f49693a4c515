"""The evaluator's gripper execution modes (eval/gripper.py)."""
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "eval"))
from gripper import GripperExecutor, latch_thresholds  # noqa: E402

COMMANDS = [1.0, 0.3, 0.05, -0.2, -0.6, -0.3, 0.2, 0.4, 0.7, -0.1]


def test_continuous_binary_and_open_are_stateless_maps_of_the_command():
    assert [GripperExecutor("continuous")(c) for c in COMMANDS] == COMMANDS
    assert [GripperExecutor("binary")(c) for c in COMMANDS] == [1, 1, 1, -1, -1, -1, 1, 1, 1, -1]
    assert [GripperExecutor("open")(c) for c in COMMANDS] == [1, 1, 1, -0.2, -0.6, -0.3, 1, 1, 1, -0.1]


def test_latch_switches_only_past_the_threshold_and_holds_in_between():
    g = GripperExecutor("latch", close_below=-0.5, open_above=0.5)
    # Stays open through the dip to -0.2, closes at -0.6, stays closed through -0.3 .. 0.4,
    # opens at 0.7 and stays open at -0.1.
    assert [g(c) for c in COMMANDS] == [1, 1, 1, 1, -1, -1, -1, -1, 1, 1]
    assert GripperExecutor("latch")(0.0) == 1.0  # a new episode's executor starts open
    # An asymmetric band: closes on the dip to -0.2, opens only at 0.7 (and -0.1 is not under -0.1).
    g = GripperExecutor("latch", close_below=-0.1, open_above=0.5)
    assert [g(c) for c in COMMANDS] == [1, 1, 1, -1, -1, -1, -1, -1, 1, 1]


def test_bad_modes_and_thresholds_are_refused():
    with pytest.raises(ValueError, match="unknown gripper mode"):
        GripperExecutor("sticky")
    for close, open_ in ((0.5, -0.5), (-1.0, 0.5), (-0.5, 1.0)):
        with pytest.raises(ValueError, match="close <= open"):
            GripperExecutor("latch", close, open_)
    assert latch_thresholds("-0.2,0.5") == (-0.2, 0.5)
    for bad in ("0.5", "a,b", "0.5,-0.5"):
        with pytest.raises(ValueError):
            latch_thresholds(bad)
