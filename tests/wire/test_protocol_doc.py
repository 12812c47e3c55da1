"""docs/protocol.md against the code: field tables, keys, constants, the example.

The doc is the contract integrators write clients from; these tests parse it and
compare it with the schemas, so the two cannot drift apart again (it once listed six of
SafeVelocity's eight fields).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cbfswarm import wire
from cbfswarm.config import SwarmConfig
from cbfswarm.wire import keys
from cbfswarm.wire.cells import CELL_SWITCH_MARGIN_M, cell_of, default_cell_size_m
from cbfswarm.wire.checks import describe

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")

UNITS = (("_radps", "rad/s"), ("_mps", "m/s"), ("_rad", "rad"), ("_s", "s"), ("_m", "m"))
"""Units the attribute names carry (a name without one says nothing)."""


def section(title: str) -> str:
    """The text of the doc's ``### title`` (or ``## title``) section."""
    match = re.search(rf"^#{{2,3}} {re.escape(title)}\n(.*?)(?=^#{{2,3}} |\Z)", DOC, re.M | re.S)
    assert match is not None, f"docs/protocol.md has no section {title!r}"
    return match.group(1)


def table_rows(text: str) -> list[list[str]]:
    """The cells of the first markdown table in ``text`` (header and rule left out)."""
    rows: list[list[str]] = []
    for line in text.splitlines():
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        rows.append(cells)
    assert len(rows) >= 2, "no table"
    return rows[2:]


def unit_of(attr: str) -> str | None:
    for suffix, unit in UNITS:
        if attr.endswith(suffix):
            return unit
    return None


@pytest.mark.parametrize("cls", list(wire.MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_field_table_matches_the_schema(cls: type[wire.Message]) -> None:
    text = section(cls.__name__)
    assert f'Tag `"{cls.TYPE_TAG}"`' in text
    rows = table_rows(text)
    documented = [row[0].strip("`") for row in rows]
    assert documented == [f.wire for f in cls.FIELDS], (
        f"{cls.__name__}: the doc lists {documented}, the code {[f.wire for f in cls.FIELDS]}"
    )
    for row, f in zip(rows, cls.FIELDS, strict=True):
        _key, attr, type_name, unit, constraint = row
        info = describe(f.check)
        expected = f"| `{f.wire}` | `{f.attr}` | {info.type_name} | {unit_of(f.attr) or unit} | "
        where = f"{cls.__name__}.{f.attr}: expected a row starting {expected}{info.constraint}"
        assert attr == f"`{f.attr}`", where
        assert type_name == info.type_name, where
        if unit_of(f.attr) is not None:
            assert unit == unit_of(f.attr), where
        assert constraint.startswith(info.constraint), where


def test_every_float_field_has_a_range() -> None:
    # "finite" let 1e300 and 2^64 through; every float field now declares its bounds.
    for cls in wire.MESSAGE_TYPES.values():
        for f in cls.FIELDS:
            info = describe(f.check)
            if info.type_name.startswith("float"):
                assert info.constraint.startswith("["), f"{cls.__name__}.{f.attr}: {info}"


def test_every_key_is_in_the_key_table() -> None:
    rows = table_rows(section("Key expressions"))
    documented = {row[0].strip("`") for row in rows}
    expected = {f"cbfswarm/<swarm>/<robot>/{topic}" for topic in keys.ROBOT_TOPICS} | {
        "cbfswarm/<swarm>/sim/tick",
        "cbfswarm/<swarm>/sim/cell/<L_mm>/<i>/<j>",
        "cbfswarm/<swarm>/sim/ready",
    }
    assert documented == expected
    for row in rows:
        assert len(row) == 5 and all(row), f"incomplete row {row}"


def test_keys_in_the_doc_are_built_by_the_code() -> None:
    swarm, robot = "s", "r1"
    concrete = {
        "sim/tick": wire.sim_tick_key(swarm),
        "sim/ready": wire.sim_ready_key(swarm),
        **{topic: wire.robot_key(swarm, robot, topic) for topic in keys.ROBOT_TOPICS},
    }
    for topic, key in concrete.items():
        pattern = f"cbfswarm/<swarm>/{topic}" if topic.startswith("sim/") else f"<robot>/{topic}"
        assert pattern in DOC
        assert key.endswith(topic)


def test_defaults_stated_in_the_doc_are_the_code_s() -> None:
    assert f"**Default swarm: `{wire.DEFAULT_SWARM}`.**" in DOC
    assert "`r0`, `r1`, ..., `r<N-1>`" in DOC
    assert f"at most **{wire.MAX_FUTURE_STAMP_S:g} s** ahead" in DOC
    assert f"PROTOCOL_VERSION = {wire.PROTOCOL_VERSION}" in DOC
    assert f"sensing radius + {CELL_SWITCH_MARGIN_M:g} m" in DOC


def test_the_cell_key_example_is_what_the_code_computes() -> None:
    config = SwarmConfig()
    size_m = default_cell_size_m(config.effective_sensing_radius_m())
    assert f"default L is **{size_m:.3f} m**" in DOC
    cell = cell_of(np.array([0.5, -0.3]), size_m)
    key = wire.sim_cell_key(wire.DEFAULT_SWARM, size_m, *cell)
    assert f"a robot at (0.5, -0.3) m is in cell {cell}" in DOC.replace("\n  ", " ")
    assert f"`{key}`" in DOC


def test_the_example_shown_is_the_example_run() -> None:
    # The doc shows docs/examples/client.py; tests/docs/test_example_client.py runs it.
    shown = re.search(r"```python\n(#!/usr/bin/env python3\n.*?)```", DOC, re.S)
    assert shown is not None, "the doc does not show the example script"
    assert shown.group(1) == (ROOT / "docs" / "examples" / "client.py").read_text()
    assert "import cbfswarm" not in shown.group(1) and "from cbfswarm" not in shown.group(1)


def test_the_example_takes_only_its_own_ack() -> None:
    # Issue 15: the doc's old example reported the coordinator's ack as its own. Every
    # issuer's acks share the robot's goal_ack key: the client must match `i` and `gs`.
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "client", ROOT / "docs" / "examples" / "client.py"
    )
    assert spec is not None and spec.loader is not None
    client_module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(client_module)

    class Payload:
        def __init__(self, data: bytes) -> None:
            self.data = data

        def to_bytes(self) -> bytes:
            return self.data

    class Sample:
        def __init__(self, message: wire.GoalAck) -> None:
            self.payload = Payload(message.encode())
            self.key_expr = "cbfswarm/swarm/r1/goal_ack"

    client = client_module.Client("r1", "client")
    client.goal_stamp_s = 5.0
    for other in (
        wire.GoalAck("r1", False, "rejected", 6.0, "coordinator", 5.0),  # another issuer
        wire.GoalAck("r1", True, "", 6.0, "client", 4.0),  # an older goal of ours
    ):
        client.on_goal_ack(Sample(other))
    assert client.ack is None
    client.on_goal_ack(Sample(wire.GoalAck("r1", True, "", 6.0, "client", 5.0)))
    assert client.ack is not None and client.ack["ok"] is True
