"""Agreed splits: adaptive responsibility over real links (realtime agents).

The lockstep exchange (:mod:`cbfswarm.agent.shares`) needs every message within a tick;
over a link that delays, loses or reorders messages its pairs fall back to their lower
end every tick. Here a pair's split of its row is instead **agreed and kept**: robot i
takes the fraction ``rho_ij`` of its row ``-2 dᵀu_i <= rho_ij gamma kappa(h)`` (each robot
from its own view, with the stale-data rule's distances, as the half-shared filter), and
the two fractions of a pair never add up to more than 1, whatever the link does.

**Protocol** (a pair in canonical order: ``lo`` the robot whose id sorts first, ``hi``
the other; one :class:`cbfswarm.wire.ShareSplits` per robot per step, one entry per
neighbour):

- *lo proposes.* Its entry to hi is ``(epoch, f)``: the fraction ``f`` it would take,
  under an epoch (the proposal's time on its own clock, strictly increasing). ``f`` moves
  the split toward the central optimum of the pair alone, ``y_lo = (b + q_lo - q_hi) /
  2`` (each robot's usage ``q = -2 dᵀû`` of its desired velocity, the pair's bound ``b``),
  clipped to ``[F, 1 - F]`` (``F`` = :data:`SPLIT_FLOOR`). A new epoch only when ``f``
  changes by more than :data:`CHANGE_TOLERANCE`; else the last proposal is re-sent.
- *hi follows and acknowledges.* It takes ``1 - f`` of the newest epoch it received
  (``F`` before any), and its entry to lo is ``(that epoch, q_hi)``: the acknowledgement
  and its usage.
- *lo counts only on what hi acknowledged.* It takes the smallest ``f`` among its
  proposals from the newest acknowledged epoch on (``F`` while none of its proposals is
  acknowledged).

**Safety.** Let ``a`` be the newest epoch lo knows acknowledged, ``e`` its newest
proposal, and ``r`` the epoch hi follows. Acknowledgements report ``r``, and ``r`` only
grows, so ``a <= r <= e``: lo's fraction ``min(f_a..f_e) <= f_r`` and the sum is at most
``f_r + 1 - f_r = 1``. Before any agreement both take ``F <= 1/2``. A lost, late or
reordered message only keeps the older agreement in force (hi takes the newest epoch it
has, lo the newest acknowledgement): it costs, at worst, the lower end of the splits
still in flight, never a collapse. A restarted agent knows nothing and takes ``F``: the
other side takes at most ``1 - F``; its new epochs (later on its clock) replace the old
ones, and acknowledgements of epochs it did not send are ignored. A neighbour whose
agent is lost is taken alone (``rho = 1``, :mod:`cbfswarm.agent.staleness`) and its
entries are forgotten. With the two fractions adding up to at most 1, the pair's row
holds wherever the half-shared filter's argument does: the realtime theorem of
:mod:`cbfswarm.agent.timing`.

Unicycles agree splits too: each certifies its executed chord against its fractions of
its rows (:mod:`cbfswarm.agent.certificate`), and the fractions of a pair add up to at
most 1 as above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cbfswarm.agent.shares import ShareCounters
from cbfswarm.cbf import FilterParams

__all__ = [
    "CHANGE_TOLERANCE",
    "SPLIT_FLOOR",
    "SplitBook",
    "SplitCounters",
    "SplitEntry",
]

FloatArray = NDArray[np.float64]

SPLIT_FLOOR = 0.1
"""``F``: the smallest fraction of a row a robot takes, and what it takes before an
agreement (any split the other side may follow leaves it at least this)."""
CHANGE_TOLERANCE = 0.01
"""lo proposes a new epoch only when its fraction moves by more than this."""
_ROUND_DOWN = 1.0 - 2.0**-50


@dataclass(frozen=True)
class SplitEntry:
    """One entry of a split message: to ``neighbor``, an epoch and a value.

    From lo: ``(epoch, fraction lo takes)``; from hi: ``(epoch it follows, its usage
    -2 dᵀû in m^2/s)``; hi's epoch is 0 before it follows any.
    """

    neighbor: str
    epoch_s: float
    value: float


@dataclass
class SplitCounters:
    """What the agreement did (counted per neighbour per step)."""

    agreed: int = 0
    """Neighbour-steps on an agreed split."""
    floor: int = 0
    """Neighbour-steps at the floor (no agreement yet, or none acknowledged)."""
    proposals: int = 0
    """New epochs proposed (as lo)."""
    rejected: int = 0
    """Entries dropped: a fraction outside ``[F, 1 - F]`` or a non-finite value."""
    sent: int = 0
    """Entries sent (one per neighbour per step)."""


class SplitBook:
    """One robot's agreed splits with each neighbour (no transport: see
    :class:`cbfswarm.agent.runtime.share_link.SplitLink`).

    Args:
        robot: This robot's id.
        params: The filter's parameters (for each pair's bound).
        floor: ``F``, in (0, 1/2].
    """

    def __init__(self, robot: str, params: FilterParams, floor: float = SPLIT_FLOOR) -> None:
        if not 0.0 < floor <= 0.5:
            raise ValueError(f"floor must be in (0, 0.5], got {floor}")
        self.robot = robot
        self.params = params
        self.floor = floor
        self.counters = SplitCounters()
        self._proposed: dict[str, dict[float, float]] = {}  # lo: epoch -> fraction
        self._acked: dict[str, float] = {}  # lo: newest acknowledged own epoch
        self._usage: dict[str, float] = {}  # lo: hi's latest usage
        self._followed: dict[str, tuple[float, float]] = {}  # hi: (epoch, lo's fraction)
        self._last_epoch = -math.inf

    def share_counters(self) -> ShareCounters:
        """The counters as the status reports shares: entries sent, neighbour-steps at
        the floor (no agreement: the "fallbacks"), entries dropped."""
        c = self.counters
        return ShareCounters(messages_sent=c.sent, fallbacks=c.floor, stale=c.rejected)

    def is_lo(self, neighbor: str) -> bool:
        """Whether this robot proposes the pair's split (its id sorts first)."""
        return self.robot < neighbor

    # ------------------------------------------------------------------ receiving
    def receive(self, sender: str, entry_epoch_s: float, value: float) -> bool:
        """One entry ``sender`` addressed to this robot; whether it was taken (an
        out-of-range proposal or a non-finite value is dropped and counted)."""
        if not (math.isfinite(entry_epoch_s) and math.isfinite(value)):
            self.counters.rejected += 1
            return False
        if self.is_lo(sender):
            # sender is hi: an acknowledgement (of an epoch of ours, else ignored) + usage.
            self._usage[sender] = value
            proposed = self._proposed.get(sender, {})
            if entry_epoch_s in proposed:
                # Older epochs are forgotten (memory); a late, older acknowledgement
                # would only widen the window lo takes its minimum over (still safe).
                self._acked[sender] = entry_epoch_s
                for old in [e for e in proposed if e < entry_epoch_s]:
                    del proposed[old]
            return True
        if not self.floor <= value <= 1.0 - self.floor:
            self.counters.rejected += 1
            return False
        followed = self._followed.get(sender)
        if followed is None or entry_epoch_s > followed[0]:
            self._followed[sender] = (entry_epoch_s, value)
        return True

    def forget(self, neighbor: str) -> None:
        """``neighbor``'s agent is lost: start over with it (floor until agreed)."""
        for table in (self._proposed, self._acked, self._usage, self._followed):
            table.pop(neighbor, None)

    # ------------------------------------------------------------------ using
    def fraction(self, neighbor: str) -> float:
        """The fraction of the pair's row this robot may take now."""
        if self.is_lo(neighbor):
            acked = self._acked.get(neighbor)
            proposed = self._proposed.get(neighbor, {})
            if acked is None or acked not in proposed:
                return self.floor
            return min(f for e, f in proposed.items() if e >= acked)
        followed = self._followed.get(neighbor)
        # Scaled toward 0 so that the float sum with lo's fraction never exceeds 1.
        return self.floor if followed is None else (1.0 - followed[1]) * _ROUND_DOWN

    def fractions(self, neighbors: Sequence[str]) -> FloatArray:
        """:meth:`fraction` of each neighbour (in order), counted."""
        values = np.array([self.fraction(n) for n in neighbors], dtype=np.float64)
        agreed = sum(self._agreed(n) for n in neighbors)
        self.counters.agreed += agreed
        self.counters.floor += len(neighbors) - agreed
        return values

    def _agreed(self, neighbor: str) -> bool:
        if self.is_lo(neighbor):
            acked = self._acked.get(neighbor)
            return acked is not None and acked in self._proposed.get(neighbor, {})
        return neighbor in self._followed

    # ------------------------------------------------------------------ sending
    def outgoing(
        self,
        now_s: float,
        position_in_world: FloatArray,
        desired_mps: FloatArray,
        neighbors: Sequence[str],
        neighbor_positions: FloatArray,
        safety_distance_m: FloatArray | None = None,
    ) -> list[SplitEntry]:
        """This step's entries, one per neighbour: proposals (as lo), acknowledgements
        with this robot's usage (as hi). ``safety_distance_m``: the distances kept (the
        stale-data rule's), default Ds."""
        if not neighbors:
            return []
        offsets = np.asarray(position_in_world, dtype=np.float64)[None, :] - neighbor_positions
        normals, bounds = self.params.pair_terms(offsets, safety_distance_m)
        usages = -(normals @ np.asarray(desired_mps, dtype=np.float64))
        entries = []
        epoch = max(now_s, math.nextafter(self._last_epoch, math.inf))
        for k, neighbor in enumerate(neighbors):
            usage, bound = float(usages[k]), float(bounds[k])
            if not self.is_lo(neighbor):
                followed = self._followed.get(neighbor)
                entries.append(
                    SplitEntry(neighbor, 0.0 if followed is None else followed[0], usage)
                )
                continue
            proposed = self._proposed.setdefault(neighbor, {})
            latest = max(proposed) if proposed else None
            wanted = self._wanted(bound, usage, self._usage.get(neighbor), latest, proposed)
            if latest is None or abs(wanted - proposed[latest]) > CHANGE_TOLERANCE:
                proposed[epoch] = wanted
                latest = epoch
                self._last_epoch = epoch
                self.counters.proposals += 1
            entries.append(SplitEntry(neighbor, latest, proposed[latest]))
        self.counters.sent += len(entries)
        return entries

    def _wanted(
        self,
        bound: float,
        own_usage: float,
        other_usage: float | None,
        latest: float | None,
        proposed: dict[float, float],
    ) -> float:
        """lo's fraction for a pair with bound ``b``: the pair's own central split
        ``(b + q_lo - q_hi) / (2 b)``, clipped; the last proposal where that is not
        defined (no usage heard yet: a half; ``b <= 0``: inside the distance kept)."""
        if other_usage is None:
            return 0.5 if latest is None else proposed[latest]
        if not bound > 1e-12:
            return 0.5 if latest is None else proposed[latest]
        wanted = (bound + own_usage - other_usage) / (2.0 * bound)
        return float(min(max(wanted, self.floor), 1.0 - self.floor))
