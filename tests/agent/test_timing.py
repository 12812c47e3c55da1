"""The realtime timing rules (issue 22): a command's window, the clock watch, and the
configuration's hold time."""

from __future__ import annotations

import pytest

from cbfswarm.agent.timing import CLOCK_JUMP_S, ClockWatch, CommandWindow
from cbfswarm.config import MAX_AUTO_HOLD_S, MIN_AUTO_HOLD_S, SwarmConfig
from cbfswarm.errors import InvalidParameterError


def test_a_command_may_act_for_the_hold_time_after_its_pose() -> None:
    window = CommandWindow(pose_stamp_s=100.0, hold_s=0.2)
    assert window.valid_until_s == pytest.approx(100.2)
    assert window.remaining_s(100.05) == pytest.approx(0.15)
    assert not window.expired(100.199)
    assert window.expired(100.2) and window.expired(101.0)


def test_the_clock_watch_reports_jumps_of_the_wall_clock_only() -> None:
    watch = ClockWatch()
    assert watch.jump_s(10.0, 1000.0) is None  # starts the watch
    assert watch.jump_s(10.5, 1000.5) is None  # both clocks advanced alike
    assert watch.jump_s(11.0, 1001.0 + 0.9 * CLOCK_JUMP_S) is None  # drift within tolerance
    jump = watch.jump_s(11.1, 1000.0)  # NTP stepped the wall clock back
    assert jump == pytest.approx(-1.1 - 0.9 * CLOCK_JUMP_S)
    assert watch.jumps == 1
    assert watch.jump_s(11.2, 1000.1) is None  # the new offset is the reference


def test_the_hold_time_defaults_to_one_over_gamma_or_a_few_unicycle_steps() -> None:
    assert SwarmConfig().hold_s == 1.0
    assert SwarmConfig(gamma_per_s=3.0).hold_s == pytest.approx(1 / 3)
    assert SwarmConfig(gamma_per_s=0.1).hold_s == MAX_AUTO_HOLD_S
    assert SwarmConfig(command_hold_s=0.3).hold_s == 0.3
    unicycle = SwarmConfig(dynamics="unicycle", dt_s=0.033)
    assert unicycle.hold_s == pytest.approx(0.33)
    assert SwarmConfig(dynamics="unicycle", dt_s=0.01).hold_s == MIN_AUTO_HOLD_S
    assert SwarmConfig(dynamics="unicycle", dt_s=0.05, gamma_per_s=3.0).hold_s == pytest.approx(
        1 / 3
    )
    assert SwarmConfig(dt_s=0.05).window_s("lockstep") == 0.05
    assert SwarmConfig(dt_s=0.05).window_s("realtime") == 1.0


def test_a_hold_beyond_one_over_gamma_is_refused() -> None:
    with pytest.raises(InvalidParameterError, match="at most 1/gamma"):
        SwarmConfig(gamma_per_s=10.0, command_hold_s=0.2)
    with pytest.raises(InvalidParameterError, match="command_hold_s"):
        SwarmConfig(command_hold_s=0.0)
