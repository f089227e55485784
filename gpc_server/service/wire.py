"""Request bodies of the measurement routes, and the bytes the store keeps per packet.

Two content types (docs/service.md, "Binary body"):

- `application/json`: `{"packets": [MeasurementPacket, ...]}`, scans as lists of numbers;
- `application/x-msgpack`: the same map in MessagePack, where a scan array may be
  `{"__nd__": "<f4" | "<f2", "shape": [n] | [p, 3], "data": <bin>}`: raw little-endian float32
  or float16, row-major, `len(data) == prod(shape) * itemsize` (the run log's array encoding).

Nothing is unpickled: msgpack ext types are refused, and arrays are rebuilt with
`numpy.frombuffer` from a dtype on a two-entry allow-list.
"""

from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import numpy as np
from pydantic import ValidationError

from api.schemas import MeasurementPacket
from gpc_server.service.errors import BodyTooLarge, MalformedBody, UnsupportedMediaType

JSON = "application/json"
MSGPACK = "application/x-msgpack"
_ND = "__nd__"
_DTYPES: dict[str, np.dtype[Any]] = {"<f4": np.dtype("<f4"), "<f2": np.dtype("<f2")}
_MAX_ARRAY_VALUES = 1 << 22


def parse_packets(
    body: bytes, content_type: str | None, *, agent_id: str | None, max_packets: int
) -> list[MeasurementPacket]:
    """Decode and validate a measurement request; `agent_id` fills packets that omit it."""
    media = (content_type or "").split(";")[0].strip().lower()
    if media == JSON:
        doc = _load_json(body)
    elif media == MSGPACK:
        doc = _load_msgpack(body)
    else:
        raise UnsupportedMediaType(
            f"Content-Type {content_type or '(none)'!r} is not read here: send {JSON} "
            f"(scans as lists) or {MSGPACK} (scans as raw float32/float16 bytes)"
        )
    raw = doc.get("packets") if isinstance(doc, dict) else doc
    if not isinstance(raw, list) or not raw:
        raise MalformedBody('the body must be {"packets": [packet, ...]} with at least one packet')
    if len(raw) > max_packets:
        raise BodyTooLarge(
            f"{len(raw)} packets in one request; the limit is {max_packets}: split the batch"
        )
    return [_validate(i, p, agent_id) for i, p in enumerate(raw)]


def _validate(index: int, raw: Any, agent_id: str | None) -> MeasurementPacket:
    if not isinstance(raw, dict):
        raise MalformedBody(f"packets[{index}] is not an object: send one map per packet")
    if agent_id is not None:
        raw = {"agent_id": agent_id, **raw}
    try:
        return MeasurementPacket.model_validate(raw)
    except ValidationError as exc:
        raise MalformedPacket(index, exc) from None


class MalformedPacket(MalformedBody):
    """A packet that decodes but does not validate; the message lists the fields to fix."""

    def __init__(self, index: int, exc: ValidationError) -> None:
        lines = [
            f"packets[{index}].{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
            for e in exc.errors(include_url=False, include_input=False)[:5]
        ]
        super().__init__("invalid packet: " + "; ".join(lines))


def _load_json(body: bytes) -> Any:
    def refuse(name: str) -> float:
        raise MalformedBody(
            f"{name} is not a number GPC accepts: send finite numbers only "
            "(0.0 for a beam with no return)"
        )

    try:
        return json.loads(body, parse_constant=refuse)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MalformedBody(
            f"the body is not valid UTF-8 JSON ({exc}): check the encoder"
        ) from None


def _load_msgpack(body: bytes) -> Any:
    def refuse_ext(code: int, data: bytes) -> Any:
        raise MalformedBody(f"msgpack extension type {code} is not accepted: use plain types")

    try:
        doc = msgpack.unpackb(
            body, raw=False, strict_map_key=True, ext_hook=refuse_ext, use_list=True
        )
    except MalformedBody:
        raise
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise MalformedBody(
            f"the body is not one valid MessagePack object ({exc}): check the encoder"
        ) from None
    return _arrays_from_wire(doc)


def _arrays_from_wire(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _ND in obj:
            return _array(obj)
        return {k: _arrays_from_wire(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_arrays_from_wire(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        raise MalformedBody(f"{obj} is not accepted: send finite numbers only")
    return obj


def _array(obj: dict[str, Any]) -> np.ndarray:
    dtype, shape, data = obj.get(_ND), obj.get("shape"), obj.get("data")
    if set(obj) != {_ND, "shape", "data"} or dtype not in _DTYPES:
        raise MalformedBody(
            'a binary array is {"__nd__": "<f4" or "<f2", "shape": [...], "data": <bin>}, '
            f"got keys {sorted(obj)} and dtype {dtype!r}"
        )
    if (
        not isinstance(shape, list)
        or not 1 <= len(shape) <= 2
        or not all(isinstance(n, int) and 0 <= n <= _MAX_ARRAY_VALUES for n in shape)
    ):
        raise MalformedBody(f"a binary array's shape is [n] or [p, 3], got {shape!r}")
    if not isinstance(data, bytes):
        raise MalformedBody("a binary array's data must be msgpack bin (raw bytes), not a string")
    n = math.prod(shape)
    if len(data) != n * _DTYPES[dtype].itemsize:
        raise MalformedBody(
            f"a {dtype} array of shape {shape} needs {n * _DTYPES[dtype].itemsize} bytes of data, "
            f"got {len(data)}: send prod(shape) * itemsize bytes, little-endian"
        )
    return np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape).astype(np.float32)


# --- encoding: the client's binary bodies and the store's packet records ----------------------


def _arrays_to_wire(obj: Any, float16: bool) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj, dtype="<f2" if float16 else "<f4")
        return {_ND: arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, dict):
        return {k: _arrays_to_wire(v, float16) for k, v in obj.items() if v is not None}
    if isinstance(obj, list | tuple):
        return [_arrays_to_wire(v, float16) for v in obj]
    return obj


def packet_to_wire(packet: MeasurementPacket, *, float16: bool = False) -> dict[str, Any]:
    """A packet as a msgpack-ready map (scan arrays as raw bytes)."""
    dumped = packet.model_dump(mode="python", exclude_none=True)
    for name in ("ranges", "range_bearings", "landmark_ranges"):
        if not dumped.get(name):
            dumped.pop(name, None)
    return _arrays_to_wire(dumped, float16)


def encode_batch(packets: list[MeasurementPacket], *, float16: bool = False) -> bytes:
    """An `application/x-msgpack` measurement body."""
    return msgpack.packb(
        {"packets": [packet_to_wire(p, float16=float16) for p in packets]}, use_bin_type=True
    )


def encode_packet(packet: MeasurementPacket) -> bytes:
    """The bytes the store keeps for one accepted packet (float32 scans: exact)."""
    return msgpack.packb(packet_to_wire(packet), use_bin_type=True)


def decode_packet(data: bytes) -> MeasurementPacket:
    return MeasurementPacket.model_validate(_load_msgpack(data))
