"""Duckiebot wheel driver (DB21M / DB21J) through ``duckietown-sdk`` over DTPS.

A Duckiebot's switchboard is a DTPS node (HTTP + websockets, port 11911); its wheels
take normalised duty cycles ``(left, right)`` in [-1, 1] on the topic
``/<vehicle>/actuator/wheels/base/pwm_filtered/`` (a ``DifferentialPWM`` message). The
SDK's ``DB21J(vehicle, host=..., port=...).motors`` pushes to that topic over a websocket;
``motors.publish((left, right))`` is fire-and-forget. Facts from the SDK's source
(duckietown-sdk 0.2.0, dtps-http 1.6.1) this driver is built around:

* Commands published before ``motors.start()`` are silently dropped.
* ``publish`` hands the value to an ``asyncio.Queue(maxsize=1)`` of the SDK's own event-loop
  thread with ``put_nowait`` from the caller's thread, which does not wake that loop: without
  a nudge only the first command ever goes out. After every publish this driver schedules a
  no-op on the SDK's loop through the SDK's public ``DTPS.get_connector(...).arun``.
* When the queue is still full the *new* value is dropped (not the old one).
* Nothing reports failure: an unreachable robot, a dropped websocket or a refused value
  only print a traceback in the SDK's thread. This driver therefore probes the topic
  itself (an HTTP ``HEAD``, as the SDK's own first request) before starting and every
  ``monitor_period_s`` after, counts a lost link, and rebuilds the SDK publisher when the
  robot answers again. It never raises from :meth:`DuckiebotWheelDriver.send` or
  :meth:`~DuckiebotWheelDriver.stop` for a lost link, so an agent keeps running (no crash
  loop); the robot's wheel driver stops the motors by itself after about 1 s without
  commands (robot-side behaviour, not checked here).
* The SDK cannot end a motors publisher: its task waits forever (on its queue, or on a
  websocket answer that never comes once the link broke). If such a task becomes garbage,
  Python's collector may destroy it from another thread than the SDK's event loop, which
  crashed the interpreter in our tests (segfault). The driver therefore keeps every task
  of the SDK's loop referenced for the life of the process (one per publisher: per driver
  and per reconnect).
* Importing the SDK needs the system library libturbojpeg (Debian/Ubuntu:
  ``apt-get install libturbojpeg0``), even though only the wheels are used.

``(v, omega)`` become duty cycles through :func:`cbfswarm.agent.mapper.unicycle_to_wheels`
with the robot's own calibration, loaded from Duckietown's kinematics YAML
(``/data/config/calibrations/kinematics/<vehicle>.yaml`` on the robot) by
:func:`load_kinematics_calibration`.

Install with ``pip install 'cbfswarm[duckiebot]'``.
"""

from __future__ import annotations

import asyncio
import http.client
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from cbfswarm.agent.mapper import WheelCalibration
from cbfswarm.agent.runtime.drivers.base import CommandWatchdog, DriveCommand, WheelDriver
from cbfswarm.errors import (
    ConfigError,
    InvalidParameterError,
    MissingExtraError,
    RobotUnreachableError,
)

__all__ = [
    "CALIBRATION_DIR",
    "DEFAULT_SWITCHBOARD_PORT",
    "EXTRA_INSTALL",
    "ROBOT_SIDE_STOP_S",
    "WHEELS_TOPIC",
    "DuckiebotConnection",
    "DuckiebotLinkReport",
    "DuckiebotWheelDriver",
    "kinematics_calibration_path",
    "load_kinematics_calibration",
]

log = logging.getLogger("cbfswarm.agent.runtime.drivers.duckiebot")

EXTRA_INSTALL = "pip install 'cbfswarm[duckiebot]'"
DEFAULT_SWITCHBOARD_PORT = 11911
"""DTPS port of a real Duckiebot's switchboard (``DEFAULT_ROBOT_SWITCHBOARD_PORT``)."""
ROBOT_SIDE_STOP_S = 1.0
"""A Duckiebot's own wheel driver stops the motors about this long after its last command
(robot-side behaviour: what is left when the agent's whole process is frozen) (s)."""
CALIBRATION_DIR = Path("/data/config/calibrations/kinematics")
"""Where a Duckiebot keeps its kinematics calibration (``<vehicle>.yaml``)."""
WHEELS_TOPIC = ("actuator", "wheels", "base", "pwm_filtered")
"""Topic path below ``/<vehicle>/`` the SDK's motors driver pushes to."""

# Tasks of the SDK's event loop, kept referenced so the collector never destroys a pending
# one from a foreign thread (see the module docstring). Touched only on that loop.
_SDK_TASKS: set[asyncio.Task[Any]] = set()


async def _retain_sdk_tasks() -> None:
    """Run on the SDK's loop: reference its live tasks, forget finished ones."""
    _SDK_TASKS.difference_update([task for task in _SDK_TASKS if task.done()])
    _SDK_TASKS.update(asyncio.all_tasks())


# Duckietown kinematics YAML key -> WheelCalibration field.
_CALIBRATION_KEYS = {
    "baseline": "baseline_m",
    "radius": "radius_m",
    "k": "k",
    "gain": "gain",
    "trim": "trim",
    "limit": "limit",
    "v_max": "v_max_mps",
    "omega_max": "omega_max_radps",
}
_IGNORED_CALIBRATION_KEYS = {"calibration_time"}


# --------------------------------------------------------------------------- calibration


def kinematics_calibration_path(vehicle: str, directory: Path = CALIBRATION_DIR) -> Path:
    """Path of ``vehicle``'s kinematics calibration on a Duckiebot."""
    return directory / f"{vehicle}.yaml"


def load_kinematics_calibration(path: str | Path) -> WheelCalibration:
    """Read a Duckietown kinematics calibration YAML into a :class:`WheelCalibration`.

    The file is what ``kinematics_node`` reads: ``baseline`` (m), ``radius`` (m), ``k``
    (wheel rad/s per unit duty), ``gain``, ``trim``, ``limit`` and optionally ``v_max``
    (m/s) and ``omega_max`` (rad/s). Keys the file lacks keep Duckietown's defaults, as
    the node does; ``calibration_time`` is ignored; other keys are logged and ignored.

    Raises:
        MissingExtraError: PyYAML is not installed.
        ConfigError: the file is missing, is not YAML, is not a mapping, or holds a value
            that is not a number or out of range (the message names the file and key).
    """
    try:
        import yaml
    except ImportError as error:
        raise MissingExtraError(
            "duckiebot", f"reading a calibration YAML needs PyYAML: {EXTRA_INSTALL}"
        ) from error
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"cannot read calibration file {path}: {error.strerror}") from error
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ConfigError(f"calibration file {path} is not valid YAML: {error}") from error
    if not isinstance(data, dict):
        raise ConfigError(
            f"calibration file {path} must be a mapping of kinematics parameters "
            f"(gain, trim, baseline, radius, k, limit), got {type(data).__name__}"
        )
    values: dict[str, float] = {}
    for key, value in data.items():
        if key in _IGNORED_CALIBRATION_KEYS:
            continue
        name = _CALIBRATION_KEYS.get(str(key))
        if name is None:
            log.warning("calibration file %s: ignoring unknown key %r", path, key)
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"calibration file {path}: {key} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"calibration file {path}: {key} must be finite, got {value!r}")
        values[name] = float(value)
    optional = {"v_max", "omega_max"}  # node parameters, not usually in the file
    missing = [k for k, v in _CALIBRATION_KEYS.items() if v not in values and k not in optional]
    if missing:
        log.warning(
            "calibration file %s has no %s: using Duckietown's defaults", path, ", ".join(missing)
        )
    try:
        return WheelCalibration(**values)
    except InvalidParameterError as error:
        raise ConfigError(f"calibration file {path}: {error}") from error


# --------------------------------------------------------------------------- connection


@dataclass(frozen=True)
class DuckiebotConnection:
    """Where a Duckiebot is and how hard to try reaching it.

    Attributes:
        host: Host name or IP of the robot (a Duckiebot answers as ``<vehicle>.local``).
        port: DTPS port of the robot's switchboard (11911 on a real robot).
        vehicle: The robot's Duckietown name (its hostname; the first path component of
            its DTPS topics). ``None``: the cbfswarm robot id.
        model: ``DB21M`` or ``DB21J`` (identical for the wheels in duckietown-sdk 0.2.0).
        probe_timeout_s: Timeout of one reachability probe (s).
        connect_attempts: Probes before giving up at start (>= 1).
        backoff_initial_s: Wait after the first failed probe at start (s); doubles after
            each failure up to ``backoff_max_s``.
        backoff_max_s: Longest wait between probes, at start and while the link is lost (s).
        monitor_period_s: Probe period while the link is up (s).
        lost_after_failures: Consecutive failed probes that make the link count as lost.
    """

    host: str
    port: int = DEFAULT_SWITCHBOARD_PORT
    vehicle: str | None = None
    model: Literal["DB21M", "DB21J"] = "DB21J"
    probe_timeout_s: float = 1.0
    connect_attempts: int = 5
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 2.0
    monitor_period_s: float = 0.5
    lost_after_failures: int = 2

    def __post_init__(self) -> None:
        if not self.host or any(c.isspace() or c in "/?#@" for c in self.host):
            raise InvalidParameterError("host", self.host, "must be a host name or IP address")
        if not 0 < self.port < 65536:
            raise InvalidParameterError("port", self.port, "must be in 1..65535")
        if self.vehicle is not None and (
            not self.vehicle or any(c.isspace() or c in "/?#%" for c in self.vehicle)
        ):
            raise InvalidParameterError(
                "vehicle", self.vehicle, "must be the robot's name (one URL path component)"
            )
        if self.model not in ("DB21M", "DB21J"):
            raise InvalidParameterError("model", self.model, "must be DB21M or DB21J")
        for name in ("probe_timeout_s", "backoff_initial_s", "backoff_max_s", "monitor_period_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InvalidParameterError(name, value, "must be a positive number of seconds")
        for name in ("connect_attempts", "lost_after_failures"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(name, getattr(self, name), "must be >= 1")


class _ProbeError(Exception):
    pass


def _probe_wheels_topic(host: str, port: int, vehicle: str, timeout_s: float) -> None:
    """``HEAD`` the robot's wheels topic, as the SDK's publisher does first.

    Raises:
        _ProbeError: no answer, an HTTP error, or an answer that is not from a DTPS node.
    """
    path = "/" + "/".join((vehicle, *WHEELS_TOPIC)) + "/"
    connection = http.client.HTTPConnection(host, port, timeout=timeout_s)
    try:
        connection.request("HEAD", path)
        response = connection.getresponse()
        response.read()
    except (OSError, http.client.HTTPException) as error:
        raise _ProbeError(f"{type(error).__name__}: {error}") from error
    finally:
        connection.close()
    if not 200 <= response.status < 300:  # 204: the topic has no value yet
        raise _ProbeError(
            f"HEAD {path} answered {response.status} {response.reason}"
            + (
                " (wrong vehicle name, or no DTPS wheels topic on this robot?)"
                if response.status == 404
                else ""
            )
        )
    if response.getheader("X-DTPS-Node-ID") is None:
        raise _ProbeError(f"HEAD {path}: the answer is not from a DTPS node")


@dataclass
class _Sdk:
    robot_classes: dict[str, Any]
    dtps: Any


def _import_sdk() -> _Sdk:
    """Import duckietown-sdk lazily, with errors that say how to fix them."""
    try:
        from duckietown.sdk.middleware.dtps import DTPS
        from duckietown.sdk.robots.duckiebot import DB21J, DB21M
    except ImportError as error:
        raise MissingExtraError(
            "duckiebot",
            f"the Duckiebot driver needs duckietown-sdk ({error}): {EXTRA_INSTALL}",
        ) from error
    except (OSError, RuntimeError) as error:
        # PyTurboJPEG looks for libturbojpeg when the SDK is imported.
        raise MissingExtraError(
            "duckiebot",
            f"duckietown-sdk is installed but cannot load the system library libturbojpeg "
            f"({error}); install it (Debian/Ubuntu: apt-get install libturbojpeg0)",
        ) from error
    # The SDK and dtps set DEBUG on their loggers at import; keep an agent's log readable.
    for name in ("duckietown-sdk", "dtps", "dtps_http"):
        logger = logging.getLogger(name)
        if logger.level < logging.WARNING:
            logger.setLevel(logging.WARNING)
    return _Sdk({"DB21M": DB21M, "DB21J": DB21J}, DTPS)


# --------------------------------------------------------------------------- driver


@dataclass
class DuckiebotLinkReport:
    """Counters of the link to the robot.

    Attributes:
        failed_sends: Commands (and brakes) not handed to the SDK because the link was lost.
        link_losses: Times the link went from up to lost.
        reconnects: Times the SDK publisher was rebuilt after a loss.
        probes_failed: Failed reachability probes (start and monitor).
        last_error: The latest link problem, for the agent's status (``None``: none yet).
        history: The last 20 link events (losses, refusals, failed reconnects).
    """

    failed_sends: int = 0
    link_losses: int = 0
    reconnects: int = 0
    probes_failed: int = 0
    last_error: str | None = None
    history: list[str] = field(default_factory=list)


class DuckiebotWheelDriver(WheelDriver):
    """Drives a DB21M / DB21J Duckiebot's wheels from the agent's ``(v, omega)``.

    Construction probes the robot (``connect_attempts`` times, exponential backoff) and
    raises :class:`RobotUnreachableError` if it never answers; then starts the SDK's motors.
    Afterwards a monitor thread keeps probing; :meth:`send` and :meth:`stop` never raise
    for a lost link: they count it in :attr:`link` and log (at most once a second).
    """

    def __init__(
        self,
        robot: str,
        connection: DuckiebotConnection,
        calibration: WheelCalibration | None = None,
    ) -> None:
        """
        Args:
            robot: This robot's cbfswarm id.
            connection: Host, port, vehicle name and retry policy.
            calibration: The robot's kinematics calibration; ``None``: Duckietown defaults.

        Raises:
            MissingExtraError: duckietown-sdk or libturbojpeg is missing.
            RobotUnreachableError: the robot did not answer at start.
        """
        super().__init__(robot, calibration)
        self.connection = connection
        self.vehicle = connection.vehicle or self.robot
        self.link = DuckiebotLinkReport()
        self._sdk = _import_sdk()
        self._connector = self._sdk.dtps.get_connector(connection.host, connection.port)
        self._lock = threading.Lock()
        self._motors: Any = None
        self._connected = False
        self._closed = threading.Event()
        self._last_warning_s = -math.inf
        self.watchdog = CommandWatchdog(
            lambda: self._publish(0.0, 0.0), name=f"duckiebot-watchdog-{self.vehicle}"
        )
        """Zeroes the wheels when a command passes its deadline (``expired`` counts it)."""
        try:
            self._connect_at_start()
        except BaseException:
            self.watchdog.close()
            raise
        self._monitor = threading.Thread(
            target=self._watch, name=f"duckiebot-link-{self.vehicle}", daemon=True
        )
        self._monitor.start()

    # ------------------------------------------------------------------ public
    @property
    def connected(self) -> bool:
        """Whether the last probes reached the robot."""
        return self._connected

    @property
    def last_error(self) -> str | None:
        """The latest link problem (``None``: none yet)."""
        return self.link.last_error

    def send(self, command: DriveCommand) -> None:
        """Send ``command``'s ``(v, omega)`` as duty cycles of this robot's calibration;
        the watchdog zeroes them at its ``valid_until_s`` unless a newer command came."""
        self._publish(*self.duty_cycles(command.v_mps, command.omega_radps))
        self.watchdog.arm(command.valid_until_s)

    def stop(self) -> None:
        """Command zero duty cycles (non-blocking; the agent may call it every period)."""
        self.watchdog.disarm()
        self._publish(0.0, 0.0)

    def motion_horizon_s(self, hold_s: float) -> float:
        """A frozen agent process freezes this driver's watchdog too: then the robot's own
        wheel driver stops it, about :data:`ROBOT_SIDE_STOP_S` after its last command."""
        return max(hold_s, ROBOT_SIDE_STOP_S)

    def close(self) -> None:
        """Brake (zeros, repeated), stop the SDK's motors, end the link monitor."""
        if self._closed.is_set():
            return
        self._closed.set()
        self.watchdog.close()
        self._monitor.join(self.connection.probe_timeout_s + 1.0)
        with self._lock:
            motors, self._motors = self._motors, None
            connected, self._connected = self._connected, False
        if motors is None:
            return
        if connected:
            for _ in range(3):
                self._publish_to(motors, 0.0, 0.0)
                time.sleep(1.0 / 60.0)
        self._stop_motors(motors)

    # ------------------------------------------------------------------ internals
    def _probe(self) -> None:
        c = self.connection
        try:
            _probe_wheels_topic(c.host, c.port, self.vehicle, c.probe_timeout_s)
        except _ProbeError:
            self.link.probes_failed += 1
            raise

    def _connect_at_start(self) -> None:
        c = self.connection
        delay_s = c.backoff_initial_s
        reason = "not tried"
        for attempt in range(1, c.connect_attempts + 1):
            try:
                self._probe()
            except _ProbeError as error:
                reason = str(error)
                log.warning(
                    "%s: robot %s at %s:%d not reachable (attempt %d/%d): %s",
                    self.robot,
                    self.vehicle,
                    c.host,
                    c.port,
                    attempt,
                    c.connect_attempts,
                    reason,
                )
                if attempt < c.connect_attempts:
                    time.sleep(delay_s)
                    delay_s = min(2.0 * delay_s, c.backoff_max_s)
                continue
            self._open_motors()
            return
        unreachable = RobotUnreachableError(c.host, c.port, c.connect_attempts, reason)
        self.link.last_error = str(unreachable)
        raise unreachable

    def _open_motors(self) -> None:
        """A fresh SDK robot and motors publisher; started, then a first brake."""
        robot_class = self._sdk.robot_classes[self.connection.model]
        sdk_robot = robot_class(self.vehicle, host=self.connection.host, port=self.connection.port)
        motors = sdk_robot.motors  # creates the SDK's publisher task on its loop
        self._connector.arun(_retain_sdk_tasks())  # runs after that task is created
        motors.start()  # commands before start() are dropped by the SDK
        with self._lock:
            self._motors = motors
            self._connected = True
        self._publish(0.0, 0.0)

    def _stop_motors(self, motors: Any) -> None:
        try:
            motors.stop()  # the SDK publishes (0, 0) five times, 1/60 s apart
        except Exception as error:  # SDK component errors (e.g. not started)
            log.debug("%s: stopping the SDK motors failed: %s", self.robot, error)
        self._nudge()

    def _nudge(self) -> None:
        # Wake the SDK's event loop so it takes the queued value (see the module docstring).
        self._connector.arun(asyncio.sleep(0))

    def _publish_to(self, motors: Any, left: float, right: float) -> bool:
        try:
            motors.publish((left, right))
        except Exception as error:  # the SDK validates the message (pydantic)
            self._note(f"the SDK refused duty cycles ({left}, {right}): {error}")
            return False
        self._nudge()
        return True

    def _publish(self, left: float, right: float) -> None:
        with self._lock:
            motors = self._motors if self._connected else None
            if motors is None:
                self.link.failed_sends += 1
        if motors is None:
            self._warn(
                f"robot {self.vehicle} unreachable: command ({left:.3f}, {right:.3f}) not "
                "sent; its wheel driver stops by itself after ~1 s without commands"
            )
            return
        if self._publish_to(motors, left, right):
            self.sent += 1
            self.last_duty = (left, right)

    def _watch(self) -> None:
        c = self.connection
        failures = 0
        delay_s = c.monitor_period_s
        while not self._closed.wait(delay_s):
            try:
                self._probe()
            except _ProbeError as error:
                failures += 1
                if self._connected and failures >= c.lost_after_failures:
                    with self._lock:
                        self._connected = False
                    self.link.link_losses += 1
                    self._note(
                        f"lost robot {self.vehicle} at {c.host}:{c.port} ({error}); "
                        "retrying, commands are dropped meanwhile"
                    )
                if not self._connected:
                    delay_s = min(max(2.0 * delay_s, c.monitor_period_s), c.backoff_max_s)
                continue
            failures = 0
            delay_s = c.monitor_period_s
            if not self._connected and not self._closed.is_set():
                self._reconnect()

    def _reconnect(self) -> None:
        with self._lock:
            old, self._motors = self._motors, None
        if old is not None:
            # Its websocket may be gone (then the SDK's publisher hangs for good): retire it.
            self._stop_motors(old)
        try:
            self._open_motors()
        except Exception as error:  # the SDK raising here must not end the monitor
            self._note(f"reconnecting to robot {self.vehicle} failed: {error}")
            return
        if self._closed.is_set():  # close() ran meanwhile and found no motors to stop
            with self._lock:
                fresh, self._motors, self._connected = self._motors, None, False
            if fresh is not None:
                self._stop_motors(fresh)
            return
        self.link.reconnects += 1
        log.warning("%s: robot %s reachable again; commands resume", self.robot, self.vehicle)

    def _note(self, message: str) -> None:
        self.link.last_error = message
        self.link.history.append(message)
        del self.link.history[:-20]
        log.error("%s: %s", self.robot, message)

    def _warn(self, message: str) -> None:
        self.link.last_error = message
        now = time.monotonic()
        if now - self._last_warning_s >= 1.0:
            self._last_warning_s = now
            log.warning("%s: %s", self.robot, message)
