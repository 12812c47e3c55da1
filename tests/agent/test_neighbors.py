"""The neighbour table: ages, sensing-radius selection, out-of-order and silent robots,
and the jump check (a pose farther from the last than its robot can have moved)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from cbfswarm.agent.neighbors import JUMP_MARGIN_M, JUMP_SLACK_S, NeighborTable
from cbfswarm.wire import Pose
from tests.support import messages


def pose(robot: str, x: float, y: float, stamp: float) -> Pose:
    return Pose(
        robot=robot, stamp_s=stamp, frame="world", x_m=x, y_m=y, theta_rad=0.0, source="sim"
    )


def test_latest_pose_and_age() -> None:
    table = NeighborTable()
    assert table.update(pose("a", 0.0, 0.0, 1.0), received_s=10.0)
    assert table.update(pose("a", 1.0, 0.0, 2.0), received_s=11.0)
    entry = table.get("a")
    assert entry is not None
    np.testing.assert_array_equal(entry.position_in_world, [1.0, 0.0])
    assert entry.age_s(11.5) == 0.5 and entry.age_s(10.0) == 0.0
    assert table.get("b") is None


def test_out_of_order_pose_is_dropped_and_counted() -> None:
    table = NeighborTable()
    table.update(pose("a", 1.0, 0.0, 2.0), received_s=1.0)
    assert not table.update(pose("a", 0.0, 0.0, 1.0), received_s=2.0)
    assert table.out_of_order == 1
    np.testing.assert_array_equal(table.get("a").position_in_world, [1.0, 0.0])  # type: ignore[union-attr]


def test_the_version_counts_the_poses_stored_and_nothing_else() -> None:
    """A realtime agent skips a step whose own pose and table version it has answered
    already (issue 22): a neighbour's new pose must change the version, a dropped one must
    not (killed the mutants ``version += 0`` and ``+= 2`` that survived scripts/mutants)."""
    table = NeighborTable(jump_speed_mps=1.0)
    assert table.version == 0
    table.update(pose("a", 0.0, 0.0, 1.0), received_s=1.0)
    table.update(pose("b", 1.0, 0.0, 1.0), received_s=1.0)
    assert table.version == 2
    table.update(pose("b", 1.1, 0.0, 2.0), received_s=2.0)  # b moved: a new table
    assert table.version == 3
    table.update(pose("b", 1.0, 0.0, 1.5), received_s=2.1)  # older than the stored one
    table.update(pose("a", 50.0, 0.0, 2.0), received_s=2.0)  # fails the jump check
    assert table.version == 3
    table.set_alive("b", False, 3.0)  # a liveliness change is a new table too
    assert table.version == 4


def test_within_selects_by_radius_excludes_self_and_sorts() -> None:
    table = NeighborTable()
    for robot, x in [("c", 0.5), ("me", 0.0), ("a", 0.2), ("far", 3.0)]:
        table.update(pose(robot, x, 0.0, 1.0), received_s=5.0)
    view = table.within(np.array([0.0, 0.0]), 1.0, now_s=6.0, exclude="me")
    assert view.robots == ("a", "c")
    np.testing.assert_array_equal(view.positions, [[0.2, 0.0], [0.5, 0.0]])
    np.testing.assert_array_equal(view.ages_s, [1.0, 1.0])
    everyone = table.within(np.array([0.0, 0.0]), float("inf"), now_s=6.0, exclude="me")
    assert everyone.robots == ("a", "c", "far")


def test_a_robot_that_stops_publishing_ages_and_is_reported() -> None:
    table = NeighborTable()
    table.update(pose("quiet", 0.0, 0.0, 1.0), received_s=0.0)
    table.update(pose("chatty", 1.0, 0.0, 1.0), received_s=0.0)
    table.update(pose("chatty", 1.0, 0.0, 2.0), received_s=4.0)
    assert table.older_than(now_s=5.0, age_s=2.0) == ("quiet",)
    # It stays in the table (it may still be there) until removed explicitly.
    assert "quiet" in table.robots()
    table.remove("quiet")
    assert table.robots() == ("chatty",)


def test_concurrent_updates_are_safe() -> None:
    table = NeighborTable()

    def writer(name: str) -> None:
        for k in range(2000):
            table.update(pose(name, float(k), 0.0, float(k)), received_s=float(k))

    threads = [threading.Thread(target=writer, args=(f"r{i}",)) for i in range(4)]
    for thread in threads:
        thread.start()
    for _ in range(200):
        table.within(np.zeros(2), 1e9, now_s=0.0)
    for thread in threads:
        thread.join()
    assert all(table.get(f"r{i}").stamp_s == 1999.0 for i in range(4))  # type: ignore[union-attr]


def test_drop_counts_messages_not_poses() -> None:
    # The status's ``drop`` once counted every pose of a late frame.
    table = NeighborTable()
    now = time.time()
    fresh = tuple(messages.pose(f"r{i}", 0.0, float(i), 2, now) for i in range(5))
    late = tuple(messages.pose(f"r{i}", 0.0, float(i), 1, now - 0.1) for i in range(5))
    table.update_all(fresh, 1.0)
    result = table.update_all(late, 1.1)
    assert result.older == 5
    assert table.out_of_order_messages == 1 and table.out_of_order == 5


def test_the_jump_check_allows_motion_and_gaps_but_not_teleports() -> None:
    speed = 0.57
    table = NeighborTable(jump_speed_mps=speed, tick_period_s=0.033)
    now = time.time()
    assert table.update(messages.pose("r1", 0.0, 0.0, 0, now), 10.0)
    # A tick later, as far as the top speed goes in a tick: fine.
    x1 = 0.033 * speed + JUMP_MARGIN_M * 0.9
    assert table.update(messages.pose("r1", x1, 0.0, 1, now), 10.033)
    # A far tick claimed by a pose arriving at once: only the arrival gap + slack counts.
    far = x1 + speed * (JUMP_SLACK_S + 0.1) + JUMP_MARGIN_M
    assert not table.update(messages.pose("r1", far, 0.0, 10**6, now + 0.2), 10.04)
    assert table.jumps == 1
    # After a long silence, a robot really moved elsewhere is taken again.
    assert table.update(messages.pose("r1", 1.0, 0.0, 200, now + 6.6), 16.6)


def test_one_older_pose_in_a_frame_counts_one_message_and_the_rest_is_stored() -> None:
    table = NeighborTable()
    table.update_all((messages.pose("r0", 0.0, 0.0, 5, 2.0),), 1.0)
    frame = (messages.pose("r0", 9.0, 0.0, 4, 1.0), messages.pose("r1", 1.0, 0.0, 4, 1.0))
    result = table.update_all(frame, 1.1)
    assert result.older == 1 and result.jumped == ()
    assert table.out_of_order == 1 and table.out_of_order_messages == 1
    # The pose after the older one is still stored.
    assert table.robots() == ("r0", "r1")
    np.testing.assert_array_equal(table.get("r0").position_in_world, [0.0, 0.0])  # type: ignore[union-attr]


def test_a_robot_standing_still_away_from_the_origin_is_no_jump() -> None:
    table = NeighborTable(jump_speed_mps=0.5, tick_period_s=0.033)
    assert table.update(messages.pose("r1", 1.0, 2.0, 7, 100.0), 10.0)
    assert table.update(messages.pose("r1", 1.0, 2.0, 8, 100.033), 10.033)
    assert table.update(messages.pose("r1", 1.0, 2.0, None, 100.066), 10.066)
    assert table.jumps == 0


@pytest.mark.parametrize("ticks", [True, False])
def test_a_pose_one_tick_later_may_have_moved_one_ticks_worth_however_late_it_came(
    ticks: bool,
) -> None:
    """The claimed time (ticks times the period, or the stamps' difference) bounds the
    motion even when the pose arrives a second later; a realtime pose (no tick) is
    timed by its stamp, also in a table that knows a tick period."""
    speed, period = 0.5, 0.033
    table = NeighborTable(jump_speed_mps=speed, tick_period_s=period)
    first = (1000, 2000) if ticks else (None, None)
    assert table.update(messages.pose("r1", 1.0, 1.0, first[0], 500.0), 10.0)
    reach = speed * period + JUMP_MARGIN_M
    late = 10.0 + 1.0  # arrival a second after the last pose
    second = (1001, 2001) if ticks else (None, None)
    assert not table.update(messages.pose("r1", 1.0 + 1.5 * reach, 1.0, second[0], 500.033), late)
    assert table.jumps == 1
    assert table.update(messages.pose("r1", 1.0, 1.0 + 0.9 * reach, second[0], 500.033), late)


def test_a_pose_claiming_an_earlier_tick_may_still_move_within_the_margin() -> None:
    """A newer stamp with an earlier tick (a simulator restarted) claims no time: the
    margin alone, never less."""
    table = NeighborTable(jump_speed_mps=0.5, tick_period_s=0.033)
    assert table.update(messages.pose("r1", 0.0, 0.0, 100, 10.0), 10.0)
    assert table.update(messages.pose("r1", 0.9 * JUMP_MARGIN_M, 0.0, 90, 10.5), 10.5)
    assert not table.update(messages.pose("r1", 0.0, 2.0 * JUMP_MARGIN_M, 80, 11.0), 11.0)


def test_a_pose_exactly_as_far_as_the_robot_can_go_is_kept() -> None:
    speed, period = 1.0, 0.25  # exact in binary: reach is one rounding of the margin
    table = NeighborTable(jump_speed_mps=speed, tick_period_s=period)
    assert table.update(messages.pose("r1", 0.0, 0.0, 0, 10.0), 10.0)
    reach = speed * period + JUMP_MARGIN_M
    assert table.update(messages.pose("r1", reach, 0.0, 1, 10.25), 11.0)
    assert not table.update(
        messages.pose("r1", 2.0 * reach + 1e-9, 0.0, 2, 10.5), 12.0
    )  # one tick: reach again


def test_a_pose_that_jumps_in_a_frame_leaves_the_others_of_that_frame_stored() -> None:
    table = NeighborTable(jump_speed_mps=0.5, tick_period_s=0.033)
    table.update_all((messages.pose("r0", 0.0, 0.0, 1, 10.0),), 10.0)
    frame = (messages.pose("r0", 5.0, 0.0, 2, 10.033), messages.pose("r1", 1.0, 0.0, 2, 10.033))
    result = table.update_all(frame, 10.033)
    assert result.jumped == ("r0",) and result.older == 0 and table.jumps == 1
    assert table.robots() == ("r0", "r1")
    np.testing.assert_array_equal(table.get("r0").position_in_world, [0.0, 0.0])  # type: ignore[union-attr]
