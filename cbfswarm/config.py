"""The swarm's control configuration, shared by every role (neutral: imports no role).

:class:`SwarmConfig` is what every robot's control step needs: the filter and its
parameters, the robot model, the commander, the mapper, the deadlock rule. The
in-process simulator adds its run length (:class:`~cbfswarm.sim.runner.SimConfig`);
agents, the coordinator's centralized filter and the simulator process all take a
``SwarmConfig``. Units are in the field names.

Each field also carries its command-line flag and help text (:func:`setting`), so the
CLI's flags, their defaults in ``--help`` and the flag named in an error message all
come from this one declaration.

The parts are built from a configuration where they live:
:func:`cbfswarm.agent.pipeline.make_commander`, ``make_local_filter``,
``make_deadlock_resolver`` and ``map_to_unicycle`` (the simulator and the agent use the
same ones), and :meth:`cbfswarm.coordinator.central_cbf.CentralFilter.from_config`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from cbfswarm import _validation
from cbfswarm.cbf import SPEED_LIMITS, ClassK, FilterParams, SpeedLimitKind, no_bind_radius_m
from cbfswarm.errors import InvalidParameterError

__all__ = [
    "CERTIFICATES",
    "CONTROLLERS",
    "DEADLOCK_RULES",
    "DEFAULT_HOLD_STEPS",
    "DYNAMICS",
    "FILTERS",
    "MAPPERS",
    "MIN_AUTO_HOLD_S",
    "RESPONSIBILITIES",
    "SHARE_RANGES",
    "CertificateMode",
    "Dynamics",
    "FilterName",
    "MapperConfig",
    "MapperName",
    "Responsibility",
    "ShareRange",
    "SwarmConfig",
    "anchor_problem",
    "config_flags",
    "flag_of",
    "setting",
]

FilterName = Literal["none", "central", "local"]
Dynamics = Literal["single", "unicycle"]
MapperName = Literal["algorithm1", "near_identity"]
ControllerName = Literal["p", "pd"]
DeadlockRule = Literal["none", "right_hand"]
CertificateMode = Literal["turn", "clip", "none"]
Responsibility = Literal["auto", "half", "adaptive"]
ShareRange = Literal["auto", "zero", "anchor"]

FILTERS: tuple[FilterName, ...] = ("none", "central", "local")
DYNAMICS: tuple[Dynamics, ...] = ("single", "unicycle")
MAPPERS: tuple[MapperName, ...] = ("algorithm1", "near_identity")
CONTROLLERS: tuple[ControllerName, ...] = ("p", "pd")
DEADLOCK_RULES: tuple[DeadlockRule, ...] = ("none", "right_hand")
CERTIFICATES: tuple[CertificateMode, ...] = ("turn", "clip", "none")
RESPONSIBILITIES: tuple[Responsibility, ...] = ("auto", "half", "adaptive")
SHARE_RANGES: tuple[ShareRange, ...] = ("auto", "zero", "anchor")

DEFAULT_HOLD_STEPS = 10
"""Realtime unicycles: a command may act this many control steps after its pose (the
default hold): long enough for a 100 ms link each way (pose and command: the unicycle
jitter test's 0.2-0.25 s), short enough that its arc stays near the chord certified."""
MIN_AUTO_HOLD_S = 0.3
"""The unicycles' default hold is at least this long (s)."""
MAX_AUTO_HOLD_S = 2.0
"""The single integrators' default hold (``1 / gamma``) is at most this long (s): a
frozen agent's robot stops within it whatever gamma."""


def setting(
    default: Any,
    flag: str,
    help: str,
    *,
    choices: tuple[str, ...] | None = None,
    metavar: str | None = None,
    shown_default: str | None = None,
) -> Any:
    """A configuration field with its command-line flag and help text (no default in
    the help: the CLI appends the field's own, or ``shown_default``)."""
    return field(
        default=default,
        metadata={
            "flag": flag,
            "help": help,
            "choices": choices,
            "metavar": metavar,
            "shown_default": shown_default,
        },
    )


def flag_of(field_name: str, config_type: type | None = None) -> str | None:
    """The command-line flag of a configuration field (``gamma_per_s`` -> ``--gamma``),
    or None if it has none."""
    for f in fields(config_type or SwarmConfig):
        if f.name == field_name:
            flag = f.metadata.get("flag")
            return str(flag) if flag else None
    return None


def config_flags(config: SwarmConfig, config_type: type | None = None) -> list[str]:
    """The command-line flags that reproduce ``config``'s fields of ``config_type``
    (default: all of ``config``'s; only values that differ from the defaults), to hand a
    configuration to a child process."""
    flags: list[str] = []
    for f in fields(config_type or type(config)):
        flag = f.metadata.get("flag")
        value = getattr(config, f.name)
        if flag and value != f.default:
            flags += [flag, repr(value) if isinstance(value, float) else str(value)]
    return flags


@dataclass(frozen=True)
class MapperConfig:
    """Parameters of the seed's Algorithm 1.

    Attributes:
        theta_max_rad: Half-angle (rad) of the cone around the body x-axis inside which
            the robot drives forward while turning; heading errors ``|e| >= theta_max``
            give pure rotation. Must be in ``(0, pi]``. Values above ``pi/2`` let the
            robot back up along an arc when the target is behind it (``v = ṽx * G`` with
            ``ṽx < 0``); the default ``pi/2`` keeps ``v >= 0``.
        gain_v: ``P_v``, dimensionless gain on the body-frame forward speed.
        gain_theta: ``P_theta`` in 1/s: ``omega = P_theta * e``.
    """

    theta_max_rad: float = math.pi / 2.0
    gain_v: float = 1.0
    gain_theta: float = 4.0

    def __post_init__(self) -> None:
        theta_max = _validation.positive("theta_max_rad", self.theta_max_rad)
        if theta_max > math.pi:
            raise InvalidParameterError("theta_max_rad", self.theta_max_rad, "must be <= pi")
        _validation.positive("gain_v", self.gain_v)
        _validation.positive("gain_theta", self.gain_theta)


@dataclass(frozen=True)
class SwarmConfig:
    """How every robot of the swarm is controlled. Units are in the names.

    Attributes:
        filter: ``none`` (raw commands), ``central`` (one QP for all) or ``local``
            (each robot its own half-shared QP).
        dynamics: ``single`` (single integrator, x' = u) or ``unicycle`` (Duckiebot:
            the filter's planar velocity goes through the motion mapper).
        dt_s: Control step (s).
        safety_distance_m: Ds (m).
        gamma_per_s: CBF gain (1/s); with single integrators h stays >= 0 exactly when
            gamma_per_s * dt_s <= 1. The seed's per-step gamma is gamma_per_s * dt_s.
        max_speed_mps: Box bound on each velocity component (m/s); the commander's
            output is saturated to this Euclidean speed.
        class_k: ``linear`` or ``cubic``.
        sensing_radius_m: Local filter only: neighbours beyond are ignored (m). ``None``
            picks the no-bind radius, where sensing no longer changes the solution.
        controller: ``p`` or ``pd``.
        gain_p_per_s: Proportional gain of the commander (1/s).
        gain_d: Derivative gain of the PD commander (dimensionless).
        goal_tolerance_m: A robot within this distance of its goal has reached it (m).
        mapper: ``algorithm1`` (seed) or ``near_identity`` (Robotarium), unicycle only.
        theta_max_rad, gain_v, gain_theta_per_s: Algorithm 1's parameters.
        projection_distance_m: Near-identity map's look-ahead distance (m).
        omega_max_radps: Turn-rate limit applied after the mapper (rad/s).
        certificate: Unicycles: how the motion the wheels execute is certified against
            each robot's own rows (:mod:`cbfswarm.agent.certificate`): ``turn`` (the
            mapper's command where its arc passes, else the closest arc the rows and
            the turn-rate limit allow; then the speed clip), ``clip`` (the speed clip
            along the arc only: safe, slower) or ``none`` (no certificate, and the
            filter sees the centres for either mapper: the unsafe behaviour before it,
            kept for comparisons).
        point_distance_m: Near-identity mapper with a certificate: the filter keeps
            the look-ahead points this far apart (m); the certificate keeps the
            centres Ds apart. ``None``: Ds for the local filter, Ds plus the
            projection distance for the central one (the measured best,
            ``benchmarks/README.md``).
        deadlock: ``right_hand`` (detect blocked robots and let them keep right, see
            :mod:`cbfswarm.agent.deadlock`) or ``none`` (the plain formulation).
        responsibility: Local filter: ``adaptive`` (each pair splits its row by one
            ADMM iteration per tick, one scalar per neighbour per tick, see
            :mod:`cbfswarm.agent.shares`; realtime agents by agreed splits,
            :mod:`cbfswarm.agent.splits`), ``half`` (the seed's fixed 1/2 : 1/2) or
            ``auto`` (adaptive, but half for realtime agents: :meth:`agrees_splits`).
        share_range: Adaptive responsibility: the range each share may take. ``zero``
            (``[0, b]``: each robot can stop), ``anchor`` (a robot that was retreating may
            go on retreating, so its neighbour may take more than b; needs exact shared
            data: single integrators, linear class-K, lockstep), or ``auto`` (``anchor``
            where its proof holds, else ``zero``; see
            :func:`cbfswarm.agent.shares.resolve_share_range`).
        speed_limit: ``box`` (``|u|_inf <= alpha``, the seed's) or ``disc``
            (``||u|| <= alpha``, a 32-gon inside the circle).
        command_hold_s: Realtime: how long one command may act after the own pose it
            was computed from (s); the simulator and the wheel drivers brake a robot
            whose command is older (``WheelCommand.valid_until_s``), and the filter and
            the certificate cover that whole window (:mod:`cbfswarm.agent.timing`).
            ``None``: :attr:`hold_s` picks it (``1 / gamma`` for single integrators).
    """

    filter: FilterName = setting(
        "local",
        "--filter",
        "safety filter: none, central (one QP for all robots) or local (each robot its "
        "own half-shared QP)",
        choices=FILTERS,
    )
    dynamics: Dynamics = setting(
        "single",
        "--dynamics",
        "robot model: single (single integrator) or unicycle (Duckiebot, through the "
        "motion mapper)",
        choices=DYNAMICS,
    )
    dt_s: float = setting(0.033, "--dt", "control step in s", metavar="S")
    safety_distance_m: float = setting(
        0.17,
        "--safety-distance",
        "Ds, centre-to-centre distance every pair keeps, in m",
        metavar="M",
    )
    gamma_per_s: float = setting(
        1.0,
        "--gamma",
        "CBF gain gamma in 1/s; h stays >= 0 for single integrators when gamma*dt <= 1; "
        "the seed paper's per-step gamma is gamma*dt",
        metavar="PER_S",
    )
    max_speed_mps: float = setting(
        0.2, "--max-speed", "alpha, bound on each velocity component, in m/s", metavar="MPS"
    )
    class_k: str = setting(
        "linear",
        "--class-k",
        "class-K function: linear (kappa(h)=h) or cubic (h^3, the Robotarium's)",
        choices=tuple(k.value for k in ClassK),
    )
    sensing_radius_m: float | None = setting(
        None,
        "--sensing-radius",
        "local filter: neighbours beyond this distance in m are ignored",
        metavar="M",
        shown_default="the no-bind radius, where sensing farther changes nothing",
    )
    controller: ControllerName = setting(
        "p", "--controller", "velocity commander: p or pd", choices=CONTROLLERS
    )
    gain_p_per_s: float = setting(
        1.0, "--gain-p", "proportional gain of the commander in 1/s", metavar="PER_S"
    )
    gain_d: float = setting(0.0, "--gain-d", "derivative gain of the pd commander")
    goal_tolerance_m: float = setting(
        0.05,
        "--goal-tolerance",
        "a robot this close to its goal (m) has reached it",
        metavar="M",
    )
    mapper: MapperName = setting(
        "algorithm1",
        "--mapper",
        "unicycle motion mapper: algorithm1 (seed) or near_identity (Robotarium)",
        choices=MAPPERS,
    )
    theta_max_rad: float = setting(
        math.pi / 2.0,
        "--theta-max",
        "Algorithm 1: heading errors beyond this (rad) rotate in place",
        metavar="RAD",
    )
    gain_v: float = setting(1.0, "--gain-v", "Algorithm 1: P_v, forward-speed gain")
    gain_theta_per_s: float = setting(
        4.0, "--gain-theta", "Algorithm 1: P_theta, turn gain in 1/s", metavar="PER_S"
    )
    projection_distance_m: float = setting(
        0.05,
        "--projection-distance",
        "near_identity mapper: look-ahead distance of the steered point, in m",
        metavar="M",
    )
    omega_max_radps: float = setting(
        8.0, "--omega-max", "turn-rate limit after the mapper, in rad/s", metavar="RADPS"
    )
    certificate: CertificateMode = setting(
        "turn",
        "--certificate",
        "unicycles: certify what the wheels execute against each robot's own rows: turn "
        "(bend the turn where the mapper's arc would break a row, then clip the speed), "
        "clip (clip the speed along the arc only) or none (no certificate: unsafe, for "
        "comparison)",
        choices=CERTIFICATES,
    )
    point_distance_m: float | None = setting(
        None,
        "--point-distance",
        "near_identity: distance in m the filter keeps between the look-ahead points "
        "(the centres are certified at Ds; adaptive shares in-process and in lockstep "
        "filter the centres, so it applies to half rows and realtime agents)",
        metavar="M",
        shown_default="Ds for the local filter, Ds + projection distance for the central one",
    )
    deadlock: DeadlockRule = setting(
        "right_hand",
        "--deadlock",
        "deadlock handling: right_hand (blocked robots keep right) or none (the plain formulation)",
        choices=DEADLOCK_RULES,
    )
    responsibility: Responsibility = setting(
        "auto",
        "--responsibility",
        "local filter: how a pair splits its row: adaptive (in-process and lockstep: one ADMM "
        "iteration per tick, one scalar per neighbour per tick, near the centralized optimum; "
        "realtime agents: splits agreed with each neighbour and kept whatever the link loses "
        "or delays), half (1/2 each, no messages) or auto (adaptive in-process and in "
        "lockstep, half for realtime agents: agreed splits measured no faster there, at twice "
        "the latency); unicycles certify what their wheels execute against their own shares",
        choices=RESPONSIBILITIES,
    )
    share_range: ShareRange = setting(
        "auto",
        "--share-range",
        "adaptive responsibility: range of each share: zero ([0, b], each robot can stop), "
        "anchor (a retreating robot may keep retreating; single integrators, linear class-K, "
        "lockstep only) or auto (anchor where its proof holds, else zero)",
        choices=SHARE_RANGES,
    )
    speed_limit: SpeedLimitKind = setting(
        "box",
        "--speed-limit",
        "speed limit: box (|u|_inf <= alpha, the seed's; diagonals up to 1.41 alpha) or disc "
        "(||u|| <= alpha, a 32-gon inside the circle, as a robot's forward speed)",
        choices=SPEED_LIMITS,
    )

    command_hold_s: float | None = setting(
        None,
        "--command-hold",
        "realtime: how long one command may act after the own pose it was computed from, "
        "in s; the simulator and the wheel drivers brake a robot whose command is older, "
        "and the filter and the certificate cover that window (gamma * hold <= 1)",
        metavar="S",
        shown_default=f"1/gamma for single integrators (at most {MAX_AUTO_HOLD_S:g} s); for "
        f"unicycles {DEFAULT_HOLD_STEPS} control steps, at least {MIN_AUTO_HOLD_S:g} s, at most "
        "1/gamma",
    )

    def __post_init__(self) -> None:
        _choice("deadlock", self.deadlock, DEADLOCK_RULES)
        _choice("filter", self.filter, FILTERS)
        _choice("dynamics", self.dynamics, DYNAMICS)
        _choice("controller", self.controller, CONTROLLERS)
        _choice("mapper", self.mapper, MAPPERS)
        _choice("certificate", self.certificate, CERTIFICATES)
        _choice("responsibility", self.responsibility, RESPONSIBILITIES)
        _choice("share_range", self.share_range, SHARE_RANGES)
        _choice("speed_limit", self.speed_limit, SPEED_LIMITS)
        _validation.positive("dt_s", self.dt_s)
        self.filter_params()  # validates Ds, gamma, speed, class_k
        if self.sensing_radius_m is not None:
            _validation.positive_or_inf("sensing_radius_m", self.sensing_radius_m)
        _validation.positive("gain_p_per_s", self.gain_p_per_s)
        _validation.non_negative("gain_d", self.gain_d)
        _validation.positive("goal_tolerance_m", self.goal_tolerance_m)
        _validation.positive("projection_distance_m", self.projection_distance_m)
        _validation.positive("omega_max_radps", self.omega_max_radps)
        if self.point_distance_m is not None:
            _validation.positive("point_distance_m", self.point_distance_m)
        if self.command_hold_s is not None:
            _validation.positive("command_hold_s", self.command_hold_s)
            if self.gamma_per_s * self.command_hold_s > 1.0:
                # A command held that long with gamma beyond 1/hold can cross h = 0
                # (single integrators: h(t) >= (1 - gamma t) h(0) only for gamma t <= 1).
                raise InvalidParameterError(
                    "command_hold_s",
                    self.command_hold_s,
                    f"must be at most 1/gamma = {1.0 / self.gamma_per_s:g} s",
                )
        self.mapper_config()
        if self.share_range == "anchor":
            problem = anchor_problem(self)
            if problem is not None:
                raise InvalidParameterError("share_range", "anchor", f"{problem}; use zero or auto")

    @property
    def hold_s(self) -> float:
        """How long one realtime command may act after the own pose it was computed from
        (s): ``command_hold_s``; else, for single integrators, ``1 / gamma`` (the longest
        the guarantee allows: over a 20 % lossy, 100 ms link the pose-to-command latency
        is 0.65 s in the median, and a shorter hold leaves no command time to act), at
        most :data:`MAX_AUTO_HOLD_S`; for unicycles :data:`DEFAULT_HOLD_STEPS` steps, at
        least :data:`MIN_AUTO_HOLD_S`, at most ``1 / gamma`` (an arc leaves its chord
        by up to ``|v omega| H^2 / 8``, 3 cm at 0.33 s at full speed and turn rate: the
        unicycle's gap, see :mod:`cbfswarm.agent.timing`)."""
        if self.command_hold_s is not None:
            return self.command_hold_s
        if self.dynamics == "single":
            return min(1.0 / self.gamma_per_s, MAX_AUTO_HOLD_S)
        auto = max(DEFAULT_HOLD_STEPS * self.dt_s, MIN_AUTO_HOLD_S)
        return min(auto, 1.0 / self.gamma_per_s)

    def window_s(self, clock: str) -> float:
        """How long one command acts, as the filter and the certificate must cover it
        (s): one step in lockstep (the simulator holds each command exactly ``dt``),
        the hold time in realtime (a command acts until it expires, however late the
        next one is)."""
        return self.hold_s if clock == "realtime" else self.dt_s

    def filter_params(self) -> FilterParams:
        """The filters' parameters."""
        return FilterParams(
            self.safety_distance_m,
            self.gamma_per_s,
            self.max_speed_mps,
            ClassK(self.class_k),
            self.speed_limit,
        )

    def mapper_config(self) -> MapperConfig:
        """Algorithm 1's parameters."""
        return MapperConfig(self.theta_max_rad, self.gain_v, self.gain_theta_per_s)

    def for_clock(self, clock: str) -> SwarmConfig:
        """This configuration as an agent on ``clock`` runs its step: in realtime,
        ``responsibility`` adaptive and auto take half rows, whose fractions the agreed
        splits then set per neighbour (:meth:`agrees_splits`,
        :mod:`cbfswarm.agent.splits`). Measured (issue 13 merge): the lockstep exchange
        over a link delaying every message 100 ms (3 ticks) fell back on 92 % of
        pair-ticks; it needs every message within a tick."""
        if self.responsibility in ("auto", "adaptive") and clock == "realtime":
            return replace(self, responsibility="half")
        return self

    def agrees_splits(self, clock: str) -> bool:
        """Whether a realtime agent splits its rows by agreement with each neighbour
        (:mod:`cbfswarm.agent.splits`): the local filter, ``responsibility`` adaptive,
        either robot model (a unicycle certifies its chord against its agreed fractions of
        its rows), the realtime clock. ``auto`` stays half in realtime:
        measured on the 16-robot grid permutation (pitch 1.5 Ds), agreed splits had 12 of
        16 at goal after 60 s against half's 13, at over twice the pose-to-command
        latency (every agent decodes every neighbour's message each step)."""
        return clock == "realtime" and self.filter == "local" and self.responsibility == "adaptive"

    @property
    def shares_adaptively(self) -> bool:
        """Whether pairs split their rows adaptively: the local filter, ``responsibility``
        adaptive or auto (realtime agents resolve auto to half first, see
        :meth:`for_clock`), either robot model: a unicycle's executed-motion certificate
        (:mod:`cbfswarm.agent.certificate`) keeps its own share of each row, and the two
        shares of a pair add up to at most the row (issue 24)."""
        return self.filter == "local" and self.responsibility in ("adaptive", "auto")

    @property
    def certified(self) -> bool:
        """Whether the executed unicycle motion is certified (unicycles, certificate on)."""
        return self.dynamics == "unicycle" and self.certificate != "none"

    @property
    def filters_points(self) -> bool:
        """Whether the filter works on the near-identity look-ahead points (with the
        certificate keeping the centres safe) rather than on the centres."""
        return self.certified and self.mapper == "near_identity"

    def filter_safety_distance_m(self) -> float:
        """The distance the planar filter keeps (m): between look-ahead points (see
        ``point_distance_m``) or, for every other robot model, Ds between centres.

        Why not Ds + 2 l (which covers the points for any heading): the certificate on
        the centres is the guarantee, so the points only steer; and a ring of 32 robots
        on 1 m (0.196 m apart) cannot even start at Ds + 2 l = 0.27 m.
        """
        if not self.filters_points:
            return self.safety_distance_m
        if self.point_distance_m is not None:
            return self.point_distance_m
        if self.filter == "central":
            return self.safety_distance_m + self.projection_distance_m
        return self.safety_distance_m

    def effective_sensing_radius_m(self) -> float:
        """The sensing radius the local filter uses (m)."""
        if self.sensing_radius_m is not None:
            return self.sensing_radius_m
        return no_bind_radius_m(self.filter_params())

    def with_options(self, **options: Any) -> Any:
        """A copy with some fields replaced (validated again)."""
        return replace(self, **options)

    def swarm_config(self) -> SwarmConfig:
        """Only the control fields (drops what a subclass adds, e.g. a run length)."""
        names = {f.name for f in fields(SwarmConfig)}
        return SwarmConfig(**{k: v for k, v in vars(self).items() if k in names})


def anchor_problem(config: SwarmConfig) -> str | None:
    """Why the anchored share range's proof does not hold for ``config`` (None if it
    does, as far as the configuration can tell: the clock and faults are checked where
    they are known, :func:`cbfswarm.agent.shares.resolve_share_range`)."""
    if config.dynamics != "single":
        return (
            "the anchored range needs single integrators (a unicycle's motion is not its command)"
        )
    if config.class_k != "linear":
        return "the anchored range needs the linear class-K function"
    if config.gamma_per_s * config.dt_s > 1.0:
        return "the anchored range needs gamma * dt <= 1"
    sensing = config.sensing_radius_m
    if sensing is not None and sensing < no_bind_radius_m(config.filter_params()):
        # Pairs beyond a smaller sensing radius keep no row, so their velocities may
        # break the pair row the lemma starts from when they come into range.
        return (
            "the anchored range needs the sensing radius at least the no-bind radius "
            f"({no_bind_radius_m(config.filter_params()):.3f} m)"
        )
    return None


def _choice(name: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise InvalidParameterError(name, value, f"must be one of {allowed}")
