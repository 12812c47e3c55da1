"""The JSON Schemas recordings carry: generated from the declared fields, they accept
every valid payload and reject what the decoders reject for shape."""

from __future__ import annotations

from typing import Any

import jsonschema
import msgpack
import pytest
from hypothesis import given, settings

from cbfswarm.wire import MESSAGE_TYPES, AgentStatus, Message, Pose, SimTick, WheelCommand
from cbfswarm.wire.messages import message_json_schema, message_type_of_key
from tests.support.wire_strategies import messages

SETTINGS = settings(derandomize=True, max_examples=100, deadline=None)


def _validator(cls: type[Message]) -> jsonschema.Draft202012Validator:
    schema = message_json_schema(cls)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@SETTINGS
@given(message=messages)
def test_every_valid_payload_matches_its_schema(message: Message) -> None:
    data = msgpack.unpackb(message.encode())
    _validator(type(message)).validate(data)


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_schema_names_every_wire_key_with_its_attribute_and_text(cls: type[Message]) -> None:
    schema = message_json_schema(cls)
    properties = schema["properties"]
    assert set(properties) == {"v", "t", *(f.wire for f in cls.FIELDS)}
    assert properties["t"] == {"const": cls.TYPE_TAG, "description": "type tag"}
    for f in cls.FIELDS:
        assert properties[f.wire]["title"] == f.attr
        assert properties[f.wire]["description"], f"{cls.__name__}.{f.attr} has no text"
    assert schema["additionalProperties"] is False
    assert sorted(schema["required"]) == sorted(properties)


def _pose_data(**changes: Any) -> dict[str, Any]:
    data: dict[str, Any] = msgpack.unpackb(Pose("r1", 1.0, "world", 0.5, 0.0, 0.0, "sim").encode())
    data.update(changes)
    return data


@pytest.mark.parametrize(
    "data",
    [
        _pose_data(extra=1),
        _pose_data(x="0.5"),
        _pose_data(k=1.5),
        _pose_data(t="wheels"),
        {k: v for k, v in _pose_data().items() if k != "th"},
    ],
    ids=["unknown key", "string for a float", "float tick", "other tag", "missing field"],
)
def test_schema_rejects_wrong_shapes(data: dict[str, Any]) -> None:
    with pytest.raises(jsonschema.ValidationError):
        _validator(Pose).validate(data)


def test_sim_tick_schema_nests_headerless_poses() -> None:
    pose_schema = message_json_schema(SimTick)["properties"]["p"]["items"]
    assert "v" not in pose_schema["properties"] and "x" in pose_schema["properties"]
    assert pose_schema["properties"]["k"]["type"] == ["integer", "null"]


@pytest.mark.parametrize(
    ("key", "cls"),
    [
        ("cbfswarm/s/r1/pose", Pose),
        ("cbfswarm/s/r1/wheels", WheelCommand),
        ("cbfswarm/s/r1/status", AgentStatus),
        ("cbfswarm/s/sim/tick", SimTick),
        ("cbfswarm/s/sim/cell/500/-1/2", SimTick),
        ("cbfswarm/s/r1/alive", None),
        ("cbfswarm/s/sim/other", None),
        ("cbfswarm/s/r1/pose/extra", None),
        ("rt/tf", None),
    ],
)
def test_message_type_of_key(key: str, cls: type[Message] | None) -> None:
    assert message_type_of_key(key) is cls
