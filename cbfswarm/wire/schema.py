"""The schema engine of the wire protocol: payload limits, message classes, decoding,
JSON Schema.

Payloads are msgpack maps with short string field names plus ``"v"`` (the protocol
version, :data:`PROTOCOL_VERSION`) and ``"t"`` (the type tag, e.g. ``"pose"``). Every
field listed in a schema must be present (optional values are sent as nil); unknown
fields are rejected. Field values are held to the checks of :mod:`cbfswarm.wire.checks`.
A payload may hold at most :data:`MAX_CONTAINERS` maps and arrays (a
:class:`~cbfswarm.wire.messages.SimTick` one more per pose).

A message is a frozen dataclass whose every field is declared once, with
:func:`wire_field`: its Python name, type and default come from the annotation, its wire
name and its check from the call. :func:`message` turns such a class into a message
type; the same checks run on construction and on decoding, so both accept the same
values. Decoding is strict: any malformed payload raises
:class:`~cbfswarm.errors.DecodeError` and nothing else.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import Any, ClassVar, Self, TypeVar, dataclass_transform

import msgpack

from cbfswarm.errors import DecodeError
from cbfswarm.wire.checks import Check, FieldError, type_name
from cbfswarm.wire.keys import invalid_parameter

__all__ = [
    "MAX_CONTAINERS",
    "MAX_PAYLOAD_BYTES",
    "PROTOCOL_VERSION",
    "MessageBase",
    "WireField",
    "json_schema",
    "message",
    "unpack",
    "wire_field",
]

PROTOCOL_VERSION = 1
"""Version carried in every payload (``"v"``); decoders accept exactly this value."""

MAX_PAYLOAD_BYTES = 1 << 20
"""Largest accepted payload (1 MiB) for every message except a ``SimTick``."""

MAX_CONTAINERS = 8
"""Most msgpack maps + arrays accepted in one payload (every message but a ``SimTick``,
which may hold one more per pose). Bounds the memory and time a hostile payload costs:
1 MiB of empty maps would otherwise become a million Python dicts."""


# --------------------------------------------------------------------------------------
# Fields and messages
# --------------------------------------------------------------------------------------


def _identity(value: object) -> object:
    return value


@dataclasses.dataclass(frozen=True, slots=True)
class WireField:
    """How one dataclass field travels: its wire name and its check.

    Attributes:
        attr: Python attribute name (filled in by :func:`message`).
        wire: Key of the field in the msgpack map.
        check: Validates and normalizes a value (construction and decoding).
        from_wire: Decodes a wire value (default ``check``); nested messages only.
        to_wire: Encodes an attribute (default identity); nested messages only.
    """

    attr: str
    wire: str
    check: Check
    from_wire: Check | None = None
    to_wire: Check = _identity


_WIRE = "cbfswarm.wire"  # key of a WireField in a dataclass field's metadata


def wire_field(
    wire: str,
    check: Check,
    *,
    default: Any = dataclasses.MISSING,
    from_wire: Check | None = None,
    to_wire: Check = _identity,
) -> Any:
    """Declare a message field: wire name ``wire``, validated by ``check``."""
    spec = WireField("", wire, check, from_wire, to_wire)
    return dataclasses.field(default=default, metadata={_WIRE: spec})


_HEADER_KEYS = frozenset({"v", "t"})

M = TypeVar("M", bound="MessageBase")


@dataclass_transform(frozen_default=True, field_specifiers=(wire_field,))
def message(
    tag: str,
    *,
    kw_only: bool = False,
    max_payload_bytes: int = MAX_PAYLOAD_BYTES,
    max_containers: int = MAX_CONTAINERS,
) -> Callable[[type[M]], type[M]]:
    """Class decorator: a frozen, slotted dataclass that is the message ``tag``."""

    def build(cls: type[M]) -> type[M]:
        made = dataclasses.dataclass(frozen=True, slots=True, kw_only=kw_only)(cls)
        specs = []
        for f in dataclasses.fields(made):  # type: ignore[arg-type]
            spec = f.metadata.get(_WIRE)
            if spec is None:
                raise TypeError(f"{cls.__name__}.{f.name}: declare it with wire_field()")
            specs.append(dataclasses.replace(spec, attr=f.name))
        wire_keys = [spec.wire for spec in specs]
        if len(set(wire_keys)) != len(wire_keys) or _HEADER_KEYS & set(wire_keys):
            raise TypeError(f"{cls.__name__}: wire field names collide: {wire_keys}")
        made.TYPE_TAG = tag
        made.MAX_PAYLOAD_BYTES = max_payload_bytes
        made.MAX_CONTAINERS = max_containers
        made.FIELDS = tuple(specs)
        made._WIRE_KEYS = frozenset(wire_keys)
        return made

    return build


def _nbytes(payload: bytes | bytearray | memoryview) -> int:
    return payload.nbytes if isinstance(payload, memoryview) else len(payload)


class _TooManyContainersError(Exception):
    pass


def unpack(
    kind: str, payload: object, limit: int, max_containers: int = MAX_CONTAINERS
) -> dict[Any, Any]:
    """Bytes -> top-level msgpack map, or DecodeError.

    At most ``max_containers`` maps + arrays are built: the hooks run as each one is
    completed, so a payload packed with empty maps fails after that many, not after a
    million allocations.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        hint = " (use sample.payload.to_bytes())" if type_name(payload) == "ZBytes" else ""
        raise DecodeError(kind, f"payload must be bytes, got {type_name(payload)}{hint}")
    size = _nbytes(payload)
    if size == 0:
        raise DecodeError(kind, "empty payload")
    if size > limit:
        raise DecodeError(kind, f"payload is {size} bytes, limit is {limit}")
    budget = max_containers

    def count(container: Any) -> Any:
        nonlocal budget
        budget -= 1
        if budget < 0:
            raise _TooManyContainersError
        return container

    try:
        data = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            timestamp=0,
            object_hook=count,
            list_hook=count,
        )
    except _TooManyContainersError:
        raise DecodeError(kind, f"more than {max_containers} maps / arrays") from None
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ...)
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise DecodeError(kind, f"not valid msgpack ({detail})"[:300]) from None
    if type(data) is not dict:
        raise DecodeError(kind, f"top level must be a map, got {type_name(data)}")
    return data


def check_version(kind: str, data: dict[Any, Any]) -> str:
    """Check ``"v"`` and return the ``"t"`` type tag."""
    version = data.get("v")
    if type(version) is not int:
        if "v" not in data:
            raise DecodeError(kind, "missing protocol version field 'v'")
        raise DecodeError(kind, f"protocol version 'v' must be an int, got {type_name(version)}")
    if version != PROTOCOL_VERSION:
        raise DecodeError(
            kind, f"unsupported protocol version {version}, expected {PROTOCOL_VERSION}"
        )
    tag = data.get("t")
    if type(tag) is not str:
        if "t" not in data:
            raise DecodeError(kind, "missing type tag field 't'")
        raise DecodeError(kind, f"type tag 't' must be a str, got {type_name(tag)}")
    return tag


class MessageBase:
    """Shared encode / decode / validation of the message dataclasses (see
    :func:`message`)."""

    __slots__ = ()

    version: ClassVar[int] = PROTOCOL_VERSION
    """Protocol version this class encodes (:data:`PROTOCOL_VERSION`)."""
    TYPE_TAG: ClassVar[str]
    """Value of the ``"t"`` field."""
    MAX_PAYLOAD_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES
    """Largest payload :meth:`decode` accepts."""
    MAX_CONTAINERS: ClassVar[int] = MAX_CONTAINERS
    """Most msgpack maps + arrays :meth:`decode` accepts in one payload."""
    FIELDS: ClassVar[tuple[WireField, ...]]
    """The fields, in declaration order (wire name and check of each)."""
    _WIRE_KEYS: ClassVar[frozenset[str]]

    def __post_init__(self) -> None:
        for f in self.FIELDS:
            value = getattr(self, f.attr)
            try:
                checked = f.check(value)
            except FieldError as exc:
                raise invalid_parameter(f.attr, value, exc.reason) from None
            if checked is not value:
                object.__setattr__(self, f.attr, checked)

    def to_wire(self) -> dict[str, Any]:
        """The field map (without ``"v"`` / ``"t"``)."""
        return {f.wire: f.to_wire(getattr(self, f.attr)) for f in self.FIELDS}

    @classmethod
    def from_wire(cls, data: dict[Any, Any], n_header: int) -> Self:
        """Build from a wire map (header already checked); raises FieldError."""
        fields = cls.FIELDS
        if len(data) != len(fields) + n_header:
            wire_keys = cls._WIRE_KEYS
            missing = sorted(wire_keys - data.keys())
            if missing:
                raise FieldError(f"missing field(s) {missing}")
            header = _HEADER_KEYS if n_header else frozenset()
            unknown = sorted(repr(k) for k in data.keys() - wire_keys - header)
            raise FieldError(f"unknown field(s) {', '.join(unknown)}"[:300])
        obj = object.__new__(cls)
        for f in fields:
            try:
                raw = data[f.wire]
            except KeyError:
                raise FieldError(f"missing field {f.wire!r} ({f.attr})") from None
            try:
                value = (f.from_wire or f.check)(raw)
            except FieldError as exc:
                raise FieldError(f"field {f.wire!r} ({f.attr}): {exc.reason}") from None
            object.__setattr__(obj, f.attr, value)
        return obj

    def encode(self) -> bytes:
        """Serialize to a msgpack payload (``{"v": 1, "t": TYPE_TAG, ...fields}``)."""
        data: dict[str, Any] = {"v": PROTOCOL_VERSION, "t": self.TYPE_TAG}
        data.update(self.to_wire())
        payload: bytes = msgpack.packb(data)
        return payload

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        """Parse and validate a payload produced by :meth:`encode` (or any other client).

        Raises:
            DecodeError: anything wrong with the payload (and no other exception).
        """
        kind = cls.TYPE_TAG
        data = unpack(kind, payload, cls.MAX_PAYLOAD_BYTES, cls.MAX_CONTAINERS)
        tag = check_version(kind, data)
        if tag != kind:
            raise DecodeError(kind, f"type tag mismatch: expected {kind!r}, got {tag[:80]!r}")
        try:
            return cls.from_wire(data, 2)
        except FieldError as exc:
            raise DecodeError(kind, exc.reason) from None


def payload_size(payload: bytes | bytearray | memoryview) -> int:
    """Size of a payload in bytes."""
    return _nbytes(payload)


# --------------------------------------------------------------------------------------
# JSON Schema of a message (for recordings that other tools decode, docs/record.md)
# --------------------------------------------------------------------------------------

_JSON_TYPES = {"float": "number", "int": "integer", "str": "string", "bool": "boolean"}
_ATTRIBUTE = re.compile(r"^ {8}(\w+): (.*)$")
_CONTINUATION = re.compile(r"^ {12}(\S.*)$")


def attribute_docs(cls: type) -> dict[str, str]:
    """The ``Attributes:`` section of a class docstring, attribute -> its text."""
    docs: dict[str, str] = {}
    current: str | None = None
    in_section = False
    for line in (cls.__doc__ or "").splitlines():
        if line.strip() == "Attributes:":
            in_section = True
            continue
        if not in_section:
            continue
        match = _ATTRIBUTE.match(line)
        if match is not None:
            current = match.group(1)
            docs[current] = match.group(2).strip()
            continue
        more = _CONTINUATION.match(line)
        if more is not None and current is not None:
            docs[current] += " " + more.group(1).strip()
        elif line.strip():
            break
    return docs


def _json_type(annotation: str, nested: dict[str, type[MessageBase]]) -> dict[str, Any]:
    parts = [part.strip() for part in annotation.split("|")]
    types: list[str] = []
    for part in parts:
        if part == "None":
            types.append("null")
        elif part in _JSON_TYPES:
            types.append(_JSON_TYPES[part])
        elif part in ("tuple[float, ...]", "tuple[str, ...]"):
            element = "number" if part == "tuple[float, ...]" else "string"
            return {"type": "array", "items": {"type": element}}
        elif part.startswith("tuple[") and part[6:-1].split(",")[0] in nested:
            item = nested[part[6:-1].split(",")[0]]
            return {"type": "array", "items": json_schema(item, header=False)}
        else:
            raise TypeError(f"no JSON type for annotation {annotation!r}")
    return {"type": types[0] if len(types) == 1 else types}


def json_schema(
    cls: type[MessageBase],
    *,
    header: bool = True,
    nested: dict[str, type[MessageBase]] | None = None,
) -> dict[str, Any]:
    """A JSON Schema (draft 2020-12) of ``cls``'s msgpack map, built from its declared
    fields (wire key, type from the annotation, text from the docstring), so a tool that
    does not know cbfswarm can decode and check a recorded payload.

    Args:
        cls: A message class (see :func:`message`).
        header: Include ``"v"`` and ``"t"`` (a top-level payload; the poses inside a
            ``SimTick`` have none).
        nested: Message classes that may appear inside (``{"Pose": Pose}``).
    """
    nested = nested or {}
    docs = attribute_docs(cls)
    properties: dict[str, Any] = {}
    if header:
        properties["v"] = {"const": PROTOCOL_VERSION, "description": "protocol version"}
        properties["t"] = {"const": cls.TYPE_TAG, "description": "type tag"}
    for f, spec in zip(dataclasses.fields(cls), cls.FIELDS, strict=True):  # type: ignore[arg-type]
        entry = _json_type(str(f.type), nested)
        entry["title"] = spec.attr
        if spec.attr in docs:
            entry["description"] = docs[spec.attr]
        properties[spec.wire] = entry
    schema: dict[str, Any] = {
        "title": cls.__name__,
        "description": (cls.__doc__ or "").strip().splitlines()[0],
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }
    if header:
        schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}
    return schema
