"""The share split of adaptive responsibility, pair by pair: both robots of a pair agree
on it bit for bit, and its two shares never add up to more than the pair's bound.

Two :class:`AgentShares` (robots ``a`` and ``b``, so ``a`` is the pair's lo) step on the
same poses and exchange their claims as the wire delivers them (a claim beyond
:data:`MAX_SHARE_CLAIM_M2PS` is dropped there); the expected shares are rebuilt from the
scalar kernels. Large speed limits make claims up to the wire's bound, far larger than
the bound of a pair a hair outside Ds: that is where computing robot hi's share with its
own mirror formula instead of ``b - y_lo`` loses the last bits (2 pairs in 200,000 then
exceeded their bound by up to 3.7e-16). Fast on purpose: ``scripts/mutants shares`` runs
this module once per mutant.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cbfswarm.agent import _share_kernels as sk
from cbfswarm.agent.shares import AgentShares, PairShare, ShareConfig, exchange_radius_m
from cbfswarm.cbf import FilterParams
from cbfswarm.wire.messages import MAX_SHARE_CLAIM_M2PS

DS = 0.17
DT = 0.033
PROPERTY = settings(max_examples=150, deadline=None, derandomize=True)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
speed_limits = st.sampled_from([0.2, 5.0, 100.0, 1000.0, 2500.0])  # m/s
claims = st.floats(-MAX_SHARE_CLAIM_M2PS, MAX_SHARE_CLAIM_M2PS)
bounds = st.one_of(
    st.floats(0.0, 1e-9), st.floats(0.0, 1.0), st.floats(0.0, 2.0 * MAX_SHARE_CLAIM_M2PS)
)


def _delivered(claims_out: tuple[tuple[str, float], ...], sender: str, to: str, tick: int) -> dict:
    """What the wire hands ``to`` of ``sender``'s claims: those within the wire's bound."""
    inbox = {}
    for receiver, q in claims_out:
        if receiver == to and math.isfinite(q) and abs(q) <= MAX_SHARE_CLAIM_M2PS:
            inbox[sender] = (tick, q)
    return inbox


def _pair_geometry(rng: np.random.Generator, alpha: float) -> tuple[np.ndarray, ...]:
    """Poses of a and b (a hair outside Ds to well apart) and desired velocities that push
    them at each other, nearly mirrored (so the two claims nearly cancel)."""
    angle = rng.uniform(0.0, 2.0 * math.pi)
    direction = np.array([math.cos(angle), math.sin(angle)])
    gap = float(rng.choice([0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.1, 0.5]))
    x_a = rng.uniform(-1.0, 1.0, 2)
    x_b = x_a + DS * (1.0 + gap) * direction
    u_a = alpha * rng.uniform(0.3, 1.0) * direction
    noise = float(rng.choice([0.0, 1e-12, 1e-9, 1e-6, 1e-3, 1.0]))
    u_b = -u_a + alpha * noise * rng.normal(size=2)
    return x_a, x_b, u_a, u_b


@PROPERTY
@given(
    seed=seeds,
    alpha=speed_limits,
    gamma=st.floats(0.1, 5.0),
    share_range=st.sampled_from(["zero", "anchor"]),
    ticks=st.integers(2, 5),
)
def test_both_robots_agree_on_the_split_and_it_never_exceeds_the_bound(
    seed: int, alpha: float, gamma: float, share_range: str, ticks: int
) -> None:
    rng = np.random.default_rng(seed)
    params = FilterParams(DS, gamma, alpha)
    config = ShareConfig(share_range)  # type: ignore[arg-type]
    a = AgentShares("a", params, config, DT)
    b = AgentShares("b", params, config, DT)
    x_a, x_b, u_a, u_b = _pair_geometry(rng, alpha)
    to_a: dict = {}
    to_b: dict = {}
    sent: tuple[float, float] | None = None  # (q_lo, q_hi) claimed at the previous tick
    for tick in range(ticks):
        step_a = a.step(tick, x_a, u_a, {"b": x_b}, to_a)
        step_b = b.step(tick, x_b, u_b, {"a": x_a}, to_b)
        lo: PairShare | None = step_a.pairs.get("b")
        hi: PairShare | None = step_b.pairs.get("a")
        assert (lo is None) == (hi is None)
        if lo is not None and hi is not None:
            bound = lo.bound
            assert hi.bound == bound
            assert lo.share + hi.share <= bound, (lo, hi)
            if "split" in (lo.rule, hi.rule):
                # A robot splits only with both claims of the last tick (its own and the
                # neighbour's): from them, robot lo takes y_lo and robot hi b - y_lo.
                assert sent is not None
                s_lo, s_hi = sk.project_pair(sent[0], sent[1], bound)
                y_lo = sk.split_share_lo(bound, s_lo, s_hi, lo.low, hi.low)
            if lo.rule == "split":
                assert lo.share == sk.round_share(y_lo)
            if hi.rule == "split":
                # Robot hi takes b - y_lo, bit for bit (not its own side's formula).
                assert hi.share == sk.round_share(bound - y_lo)
            for mine in (lo, hi):
                if mine.rule == "fallback":
                    assert mine.share == sk.round_share(mine.low)
            if lo.rule == "new" or hi.rule == "new":
                assert lo.rule == hi.rule == "new"
                y_lo = sk.fresh_share_lo(bound, lo.low, hi.low)
                assert (lo.share, hi.share) == (
                    sk.round_share(y_lo),
                    sk.round_share(bound - y_lo),
                )
        q_lo = dict(step_a.claims).get("b")
        q_hi = dict(step_b.claims).get("a")
        sent = None if q_lo is None or q_hi is None else (q_lo, q_hi)
        to_a = _delivered(step_b.claims, "b", "a", tick)
        to_b = _delivered(step_a.claims, "a", "b", tick)
        # The robots move a little (both see the same poses); the desired speeds persist.
        x_a = x_a + DT * step_a.velocity
        x_b = x_b + DT * step_b.velocity


def test_the_agreement_test_reaches_claims_far_beyond_the_bound() -> None:
    """The geometry above does make claims of hundreds of m^2/s against bounds of
    1e-9 m^2/s and less (where the mirror formula loses bits)."""
    rng = np.random.default_rng(7)
    params = FilterParams(DS, 1.0, 2000.0)
    largest, ratio = 0.0, 0.0
    for _ in range(20):
        a = AgentShares("a", params, ShareConfig("zero"), DT)
        b = AgentShares("b", params, ShareConfig("zero"), DT)
        x_a, x_b, u_a, u_b = _pair_geometry(rng, 2000.0)
        step_a = a.step(0, x_a, u_a, {"b": x_b}, {})
        b.step(0, x_b, u_b, {"a": x_a}, {})
        q = abs(dict(step_a.claims)["b"])
        largest = max(largest, q)
        ratio = max(ratio, q / max(step_a.pairs["b"].bound, 1e-300))
    assert 100.0 <= largest <= MAX_SHARE_CLAIM_M2PS and ratio > 1e9


# ------------------------------------------------------------------------- the kernels


@settings(max_examples=400, deadline=None, derandomize=True)
@given(q_lo=claims, q_hi=claims, bound=bounds, low=st.floats(-1.0, 1.0), high=st.floats(-1.0, 1.0))
def test_the_split_of_any_two_claims_stays_within_the_bound(
    q_lo: float, q_hi: float, bound: float, low: float, high: float
) -> None:
    """Whatever the claims (the wire lets through up to its bound), the projected pair
    sums to at most b, robot lo's share lies in its range (anchored lower ends may be
    negative, or above b/2), and the rounded shares ``y_lo`` and ``b - y_lo`` add up to
    at most b."""
    lo_lo, lo_hi = low * bound, high * bound
    assume(lo_lo + lo_hi <= bound)  # the range is never empty (the anchor lemma)
    s_lo, s_hi = sk.project_pair(q_lo, q_hi, bound)
    if q_lo + q_hi <= bound:
        assert (s_lo, s_hi) == (q_lo, q_hi)
    else:
        assert s_hi == bound - s_lo
        # The projection moves both claims by the same amount (onto s_lo + s_hi = b).
        assert math.isclose(q_lo - s_lo, q_hi - s_hi, rel_tol=1e-12, abs_tol=1e-12)
    y_lo = sk.split_share_lo(bound, s_lo, s_hi, lo_lo, lo_hi)
    assert lo_lo <= y_lo <= bound - lo_hi
    expected = min(max(0.5 * (bound + s_lo - s_hi), lo_lo), bound - lo_hi)
    assert y_lo == expected
    assert sk.round_share(y_lo) + sk.round_share(bound - y_lo) <= bound
    fresh = sk.fresh_share_lo(bound, lo_lo, lo_hi)
    assert fresh == min(max(0.5 * bound, lo_lo), bound - lo_hi)
    assert sk.round_share(fresh) + sk.round_share(bound - fresh) <= bound


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    y=st.floats(-2.0 * MAX_SHARE_CLAIM_M2PS, 2.0 * MAX_SHARE_CLAIM_M2PS).filter(
        lambda y: y == 0.0 or abs(y) >= sys.float_info.min  # subnormals have no 2^-50
    )
)
def test_rounding_moves_a_share_toward_minus_infinity_by_a_relative_2_to_the_minus_50(
    y: float,
) -> None:
    rounded = sk.round_share(y)
    assert rounded <= y
    assert abs(rounded - y) <= 2.0**-49 * abs(y)
    if y != 0.0:
        assert rounded < y and math.copysign(1.0, rounded) == math.copysign(1.0, y)
    else:
        assert rounded == 0.0


def test_a_share_of_zero_stays_zero_and_the_scale_is_the_documented_one() -> None:
    assert sk.round_share(0.0) == 0.0
    assert sk.round_share(1.0) == sk.SHARE_ROUNDING == 1.0 - 2.0**-50
    assert sk.round_share(-1.0) == -1.0 / sk.SHARE_ROUNDING


# ------------------------------------------------------------------------ the rules


def _pair(share_range: str = "zero") -> tuple[AgentShares, AgentShares, dict]:
    params = FilterParams(DS, 1.0, 0.2)
    config = ShareConfig(share_range)  # type: ignore[arg-type]
    poses = {"a": np.array([0.0, 0.0]), "b": np.array([0.3, 0.0])}
    return AgentShares("a", params, config, DT), AgentShares("b", params, config, DT), poses


def _step(agent: AgentShares, tick: int, poses: dict, inbox: dict) -> PairShare:
    other = "b" if agent.robot == "a" else "a"
    # Not mirrored: the two robots' claims (and so their projected targets) differ.
    desired = np.array([0.2, 0.0]) if agent.robot == "a" else np.array([-0.12, 0.05])
    step = agent.step(tick, poses[agent.robot], desired, {other: poses[other]}, inbox)
    return step.pairs[other], step


def test_a_new_pair_splits_its_bound_in_half_and_then_by_the_claims() -> None:
    a, b, poses = _pair()
    (lo, step_a), (hi, step_b) = _step(a, 0, poses, {}), _step(b, 0, poses, {})
    assert lo.rule == hi.rule == "new" and a.counters.new_pairs == 1
    assert lo.share == sk.round_share(0.5 * lo.bound)
    assert hi.share == sk.round_share(lo.bound - 0.5 * lo.bound)
    assert (lo.low, lo.high) == (0.0, lo.bound)
    assert a.expected(1) == ("b",) and a.expected(2) == ()
    assert len(step_a.claims) == 1 and a.counters.messages_sent == 1
    q_lo, q_hi = step_a.claims[0][1], step_b.claims[0][1]
    (lo, _), (hi, _) = (
        _step(a, 1, poses, {"b": (0, q_hi)}),
        _step(b, 1, poses, {"a": (0, q_lo)}),
    )
    assert lo.rule == hi.rule == "split" and a.counters.splits == 1
    y_lo = sk.split_share_lo(lo.bound, *sk.project_pair(q_lo, q_hi, lo.bound), 0.0, 0.0)
    assert lo.share == sk.round_share(y_lo) and hi.share == sk.round_share(lo.bound - y_lo)


@pytest.mark.parametrize("tagged", [None, 0, 5])
def test_without_the_neighbours_message_of_the_last_tick_a_robot_takes_its_lower_end(
    tagged: int | None,
) -> None:
    """Lost (no message), late (tagged two ticks back) or early (a future tag): the
    lower end, counted; the message of the right tick gives the split."""
    a, _, poses = _pair()
    _step(a, 0, poses, {})
    _step(a, 1, poses, {"b": (0, 0.01)})
    inbox = {} if tagged is None else {"b": (tagged, 0.01)}
    lo, step = _step(a, 2, poses, inbox)
    assert lo.rule == "fallback" and lo.share == 0.0 and a.counters.fallbacks == 1
    assert a.counters.stale == (0 if tagged is None else 1)
    assert step.velocity[0] <= 1e-12  # share 0: it may not approach b at all
    assert a.counters.gaps == 0
    lo, _ = _step(a, 3, poses, {"b": (2, 0.01)})
    assert lo.rule == "split" and a.counters.splits == 2


def test_a_pair_that_left_the_exchange_radius_is_new_again() -> None:
    a, _, poses = _pair()
    _step(a, 0, poses, {})
    far = {"a": poses["a"], "b": np.array([exchange_radius_m(a.params) + 0.1, 0.0])}
    step = a.step(1, far["a"], np.zeros(2), {"b": far["b"]}, {"b": (0, 0.01)})
    assert "b" not in step.pairs and step.claims == () and a.expected(2) == ()
    lo, _ = _step(a, 2, poses, {"b": (1, 0.01)})
    assert lo.rule == "new" and a.counters.new_pairs == 2


def test_the_anchored_range_lets_a_retreating_robot_keep_retreating() -> None:
    """Robot a moved away from b by 1 mm in a tick: its lower end is kappa times its own
    usage (negative: it must keep retreating at least that fast), b's range grows by as
    much beyond the bound."""
    a, b, poses = _pair("anchor")
    _step(a, 0, poses, {})
    _step(b, 0, poses, {})
    moved = {"a": np.array([-0.001, 0.0]), "b": poses["b"]}
    lo, _ = _step(a, 1, moved, {})
    hi, _ = _step(b, 1, moved, {})
    d = moved["a"] - moved["b"]
    usage = -2.0 * d @ (np.array([-0.001, 0.0]) / DT)  # a_lo = -2 d times a's velocity
    kappa = (1.0 - DT) * (1.0 - 1e-9)
    assert math.isclose(lo.low, kappa * usage, rel_tol=1e-12) and lo.low < 0.0
    assert hi.low == 0.0 and math.isclose(hi.high, lo.bound - lo.low, rel_tol=1e-15)


def _usage(agent: AgentShares, step_plan: np.ndarray, poses: dict, other: str) -> float:
    """``a_ij u^A`` of the robot's plan, as the filter computes it (``a = -2 d`` for
    robot lo, ``2 d`` for robot hi, ``d = x_lo - x_hi``)."""
    mine, theirs = poses[agent.robot], poses[other]
    x_lo, x_hi = (mine, theirs) if agent.robot < other else (theirs, mine)
    n0, n1 = 2.0 * (x_lo[0] - x_hi[0]), 2.0 * (x_lo[1] - x_hi[1])
    a0, a1 = (-n0, -n1) if agent.robot < other else (n0, n1)
    return a0 * step_plan[0] + a1 * step_plan[1]


def test_the_claims_are_the_admm_messages_of_the_kept_state() -> None:
    """Each tick's claim is ``q = r a u^A + (1 - r) s + w`` of the state the rule keeps:
    a new pair starts from its share and no dual; a split from the projected pair and
    the dual ``q - s``; a fallback keeps the last tick's state; after a missed tick the
    state restarts from the lower end (bit for bit)."""
    a, b, poses = _pair()
    r = a.config.relaxation
    state = {}  # robot -> (s, w) the next claim is built from
    # Tick 0: new pair.
    (lo, step_a), (hi, step_b) = _step(a, 0, poses, {}), _step(b, 0, poses, {})
    state = {"a": (lo.share, 0.0), "b": (hi.share, 0.0)}
    for agent, step, other in ((a, step_a, "b"), (b, step_b, "a")):
        s_kept, w_kept = state[agent.robot]
        assert step.claims == (
            (other, sk.message(_usage(agent, step.plan, poses, other), s_kept, w_kept, r)),
        )
    q = {"a": step_a.claims[0][1], "b": step_b.claims[0][1]}
    # Tick 1: both messages: the split.
    (lo, step_a), (hi, step_b) = (
        _step(a, 1, poses, {"b": (0, q["b"])}),
        _step(b, 1, poses, {"a": (0, q["a"])}),
    )
    assert lo.rule == hi.rule == "split"
    s_lo, s_hi = sk.project_pair(q["a"], q["b"], lo.bound)
    assert s_lo != s_hi
    state = {"a": (s_lo, q["a"] - s_lo), "b": (s_hi, q["b"] - s_hi)}
    for agent, step, other in ((a, step_a, "b"), (b, step_b, "a")):
        s_kept, w_kept = state[agent.robot]
        assert step.claims[0][1] == sk.message(
            _usage(agent, step.plan, poses, other), s_kept, w_kept, r
        )
    # Tick 2: no message: the fallback keeps the state of tick 1.
    (lo, step_a), (hi, step_b) = _step(a, 2, poses, {}), _step(b, 2, poses, {})
    assert lo.rule == hi.rule == "fallback"
    for agent, step, other in ((a, step_a, "b"), (b, step_b, "a")):
        s_kept, w_kept = state[agent.robot]
        assert step.claims[0][1] == sk.message(
            _usage(agent, step.plan, poses, other), s_kept, w_kept, r
        )
    # Tick 4 after a missed tick 3: the lower end and no dual, whatever state it had.
    lo, step_a = _step(a, 4, poses, {"b": (3, 0.01)})
    assert lo.rule == "fallback" and a.counters.gaps == 1
    assert step_a.claims[0][1] == sk.message(_usage(a, step_a.plan, poses, "b"), lo.low, 0.0, r)


def test_a_pair_entering_with_an_anchored_range_takes_the_clipped_half() -> None:
    """Robot a drove at b fast while out of the exchange radius and b backed away: their
    lower ends at the new pair are far from b/2 (a's above it, b's negative); a new pair
    splits b/2 clipped to a's range, and b takes the rest."""
    params = FilterParams(DS, 1.0, 0.2)
    config = ShareConfig("anchor")
    a, b = AgentShares("a", params, config, DT), AgentShares("b", params, config, DT)
    radius = exchange_radius_m(params)
    before = {"a": np.array([0.0, 0.0]), "b": np.array([radius + 0.008, 0.0])}
    # a closes 2 m/s, b opens 1.5 m/s: 0.5 m/s net, within what the bound allows.
    after = {"a": np.array([2.0 * DT, 0.0]), "b": before["b"] + np.array([1.5 * DT, 0.0])}
    for agent in (a, b):
        other = "b" if agent.robot == "a" else "a"
        step = agent.step(0, before[agent.robot], np.zeros(2), {other: before[other]}, {})
        assert step.pairs == {}
    lo = a.step(1, after["a"], np.zeros(2), {"b": after["b"]}, {}).pairs["b"]
    hi = b.step(1, after["b"], np.zeros(2), {"a": after["a"]}, {}).pairs["a"]
    assert lo.rule == hi.rule == "new"
    assert lo.low > 0.5 * lo.bound and hi.low < 0.0
    y_lo = sk.fresh_share_lo(lo.bound, lo.low, hi.low)
    assert y_lo == lo.low
    assert (lo.share, hi.share) == (sk.round_share(y_lo), sk.round_share(lo.bound - y_lo))
