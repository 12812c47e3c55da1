"""Agreed splits (issue 22): whatever the link does to the messages (delay, loss,
reordering, duplication) and whatever the agents do (restart), the two fractions of a
pair never add up to more than 1; on a working link they agree and follow the pair's
central split."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfswarm.agent.splits import SPLIT_FLOOR, SplitBook
from cbfswarm.cbf import ClassK, FilterParams

PARAMS = FilterParams(0.17, 1.0, 0.2, ClassK.LINEAR)


def _books() -> tuple[SplitBook, SplitBook]:
    return SplitBook("a", PARAMS), SplitBook("b", PARAMS)  # "a" is lo


def _send(book: SplitBook, now: float, me: np.ndarray, other: np.ndarray, desired) -> list:
    peer = "b" if book.robot == "a" else "a"
    return book.outgoing(now, me, np.asarray(desired, float), [peer], other[None, :])


events = st.lists(
    st.tuples(
        # Mostly sending and delivering (in any order), now and then a loss or a restart.
        st.sampled_from(
            ["a_sends"] * 4 + ["b_sends"] * 4 + ["deliver"] * 8 + ["drop", "restart_a", "restart_b"]
        ),
        st.integers(0, 20),  # which message in flight (reordering)
        st.floats(-0.2, 0.2),  # desired x of the sender
    ),
    min_size=10,
    max_size=80,
)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(events=events, gap=st.floats(0.18, 0.6))
def test_the_two_fractions_never_add_up_to_more_than_one(
    events: list[tuple[str, int, float]], gap: float
) -> None:
    lo, hi = _books()
    xa, xb = np.array([0.0, 0.0]), np.array([gap, 0.0])
    flight: list[tuple[SplitBook, str, float, float]] = []  # (to, sender, epoch, value)
    now = 100.0
    for kind, pick, vx in events:
        now += 0.01
        if kind == "a_sends":
            flight += [(hi, "a", e.epoch_s, e.value) for e in _send(lo, now, xa, xb, (vx, 0))]
        elif kind == "b_sends":
            flight += [(lo, "b", e.epoch_s, e.value) for e in _send(hi, now, xb, xa, (vx, 0))]
        elif kind == "deliver" and flight:
            to, sender, epoch, value = flight[pick % len(flight)]  # any order, duplicates
            if pick % 3:
                flight.remove((to, sender, epoch, value))
            (lo if to is lo else hi).receive(sender, epoch, value)
        elif kind == "drop" and flight:
            flight.pop(pick % len(flight))
        elif kind == "restart_a":
            lo = SplitBook("a", PARAMS)
            flight = [m for m in flight if m[0] is not lo]
        elif kind == "restart_b":
            hi = SplitBook("b", PARAMS)
        # Messages in flight to a restarted book still arrive (addressed by id).
        flight = [((lo if to.robot == "a" else hi), s, e, v) for to, s, e, v in flight]
        total = lo.fraction("b") + hi.fraction("a")
        assert total <= 1.0, (total, kind)
        assert lo.fraction("b") >= SPLIT_FLOOR * (1 - 1e-12)
        assert hi.fraction("a") >= SPLIT_FLOOR * (1 - 1e-12)


def test_on_a_working_link_the_pair_agrees_on_its_central_split() -> None:
    """a drives at b (b stands still): the pair's own optimum gives a more of the row,
    both take what they agreed after one round trip, and the sum is the whole row."""
    lo, hi = _books()
    xa, xb = np.array([0.0, 0.0]), np.array([0.3, 0.0])
    assert lo.fraction("b") == hi.fraction("a") == SPLIT_FLOOR
    for step in range(3):
        now = 10.0 + 0.03 * step
        for e in _send(hi, now, xb, xa, (0.0, 0.0)):
            lo.receive("b", e.epoch_s, e.value)
        for e in _send(lo, now, xa, xb, (0.2, 0.0)):
            hi.receive("a", e.epoch_s, e.value)
    for e in _send(hi, 11.0, xb, xa, (0.0, 0.0)):
        lo.receive("b", e.epoch_s, e.value)  # the acknowledgement
    f_lo, f_hi = lo.fraction("b"), hi.fraction("a")
    assert f_lo > 0.5 > f_hi
    assert abs(f_lo + f_hi - 1.0) < 1e-12
    offsets = (xa - xb)[None, :]
    normal, bound = PARAMS.pair_terms(offsets)
    q_lo = -float(normal[0] @ [0.2, 0.0])
    expected = (float(bound[0]) + q_lo - 0.0) / (2 * float(bound[0]))
    assert f_lo == min(max(expected, SPLIT_FLOOR), 1 - SPLIT_FLOOR)


def test_an_unacknowledged_proposal_is_not_counted_on_and_losses_keep_the_agreement() -> None:
    lo, hi = _books()
    xa, xb = np.array([0.0, 0.0]), np.array([0.3, 0.0])
    (proposal,) = _send(lo, 1.0, xa, xb, (0.0, 0.0))  # no usage of b yet: a half
    hi.receive("a", proposal.epoch_s, proposal.value)
    assert lo.fraction("b") == SPLIT_FLOOR  # not acknowledged yet
    (ack,) = _send(hi, 1.01, xb, xa, (0.0, 0.0))
    lo.receive("b", ack.epoch_s, ack.value)
    assert lo.fraction("b") == 0.5 and abs(hi.fraction("a") - 0.5) < 1e-12
    # b now drives at a: lo proposes less for itself, but every message is lost: both
    # keep the agreed half (no collapse), lo the smaller of the two while in flight.
    lo.receive("b", ack.epoch_s, -float(PARAMS.pair_terms((xb - xa)[None, :])[0][0] @ [-0.2, 0]))
    (newer,) = _send(lo, 1.02, xa, xb, (0.0, 0.0))
    assert newer.value < 0.5 and lo.fraction("b") == newer.value
    assert abs(hi.fraction("a") - 0.5) < 1e-12
    # Out-of-range proposals are dropped and counted.
    assert not hi.receive("a", 5.0, 0.95) and hi.counters.rejected == 1


def _usage_of_b_toward_a(vx: float, xa: np.ndarray, xb: np.ndarray) -> float:
    normal, _ = PARAMS.pair_terms((xb - xa)[None, :])
    return -float(normal[0] @ [vx, 0.0])


def test_a_proposal_overtaken_by_a_newer_one_is_never_followed() -> None:
    """Reordering: hi follows the newest epoch it has; an older one arriving later is
    ignored (following it would give hi more than lo left it)."""
    lo, hi = _books()
    xa, xb = np.array([0.0, 0.0]), np.array([0.3, 0.0])
    lo.receive("b", 0.0, _usage_of_b_toward_a(-0.2, xa, xb))  # b drives at a: f small
    (older,) = _send(lo, 1.0, xa, xb, (0.0, 0.0))
    lo.receive("b", 0.0, _usage_of_b_toward_a(0.0, xa, xb))  # b stopped: f back up
    (newer,) = _send(lo, 1.1, xa, xb, (0.2, 0.0))
    assert older.value < newer.value
    hi.receive("a", newer.epoch_s, newer.value)
    (ack,) = _send(hi, 1.2, xb, xa, (0.0, 0.0))
    lo.receive("b", ack.epoch_s, ack.value)
    assert lo.fraction("b") == newer.value
    hi.receive("a", older.epoch_s, older.value)  # late
    assert lo.fraction("b") + hi.fraction("a") <= 1.0


def test_a_late_acknowledgement_of_an_older_epoch_does_not_move_lo_back() -> None:
    """lo counts on the newest epoch acknowledged: an older acknowledgement arriving
    late must not make it count on proposals hi has already left."""
    lo, hi = _books()
    xa, xb = np.array([0.0, 0.0]), np.array([0.3, 0.0])
    (first,) = _send(lo, 1.0, xa, xb, (0.0, 0.0))  # a half
    hi.receive("a", first.epoch_s, first.value)
    (ack_first,) = _send(hi, 1.05, xb, xa, (0.0, 0.0))
    lo.receive("b", 0.0, _usage_of_b_toward_a(-0.2, xa, xb))  # b drives at a
    (second,) = _send(lo, 1.1, xa, xb, (0.0, 0.0))  # lo asks for less
    assert second.value < first.value
    hi.receive("a", second.epoch_s, second.value)
    (ack_second,) = _send(hi, 1.15, xb, xa, (0.0, 0.0))
    lo.receive("b", ack_second.epoch_s, ack_second.value)
    lo.receive("b", 0.0, _usage_of_b_toward_a(0.0, xa, xb))
    (third,) = _send(lo, 1.2, xa, xb, (0.2, 0.0))  # lo would take more again
    assert third.value > second.value
    lo.receive("b", ack_first.epoch_s, ack_first.value)  # late, older
    # hi follows the second epoch: lo may not count on more than it.
    assert lo.fraction("b") + hi.fraction("a") <= 1.0
