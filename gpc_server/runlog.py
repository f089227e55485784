"""The run log (`.gpclog`): every replayable run, simulated, real or logged by the service.

Format (see docs/run-log.md): one zstandard stream of msgpack records. Record 0 is the header
(`format`, `version`, `meta`, `agents`); then `packet` and `truth` records in arrival order;
last an `end` record with the record count, so a truncated file is detected.
Arrays (scans) are stored as raw little-endian float32 or float16 bytes, never as lists.
Reading streams record by record; nothing is ever unpickled.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, BinaryIO

import msgpack
import numpy as np
import zstandard
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from api.errors import RunLogError
from api.schemas import AgentSpec, GroundTruth, MeasurementPacket

if TYPE_CHECKING:
    from gpc_server.trajectory import Trajectory

FORMAT_NAME = "gpclog"
FORMAT_VERSION = 1
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_ND = "__nd__"


class RunMeta(BaseModel):
    """What a run is: its source, and for the simulator everything needed to regenerate it."""

    model_config = ConfigDict(extra="allow")

    dataset: str
    description: str = ""
    world: str | None = None
    seed: int | None = None
    dt_s: float | None = None
    config: dict[str, Any] = Field(default_factory=dict)
    map_walls_xy_m: list[list[float]] | None = None  # known map M, (W, 4) wall segments
    landmarks_xy_m: dict[str, tuple[float, float]] | None = None  # known landmarks of M


class RunHeader(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: str = FORMAT_NAME
    version: int = FORMAT_VERSION
    meta: RunMeta
    agents: list[AgentSpec]


@dataclass
class RunLog:
    """A whole run in memory: header, packets in arrival order, ground truth."""

    header: RunHeader
    packets: list[MeasurementPacket] = field(default_factory=list)
    truth: list[GroundTruth] = field(default_factory=list)

    @property
    def agents(self) -> dict[str, AgentSpec]:
        return {a.agent_id: a for a in self.header.agents}

    def truth_trajectories(self) -> dict[str, Trajectory]:
        """Ground truth per agent as world-frame trajectories (empty if the run has none)."""
        from gpc_server.trajectory import Trajectory

        rows: dict[str, list[GroundTruth]] = {}
        for g in self.truth:
            rows.setdefault(g.agent_id, []).append(g)
        return {
            agent: Trajectory(
                stamps_s=np.array([g.stamp_s for g in gs]),
                xyt=np.array([[g.pose.x, g.pose.y, g.pose.theta] for g in gs]),
                cov_xyt=None,
            )
            for agent, gs in rows.items()
        }


# --- encoding -----------------------------------------------------------------------------------


def _encode(obj: Any, float16: bool) -> Any:
    if isinstance(obj, np.ndarray):
        arr = obj.astype(
            "<f2" if float16 and obj.dtype.kind == "f" else obj.dtype.newbyteorder("<")
        )
        return {_ND: arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, dict):
        return {k: _encode(v, float16) for k, v in obj.items() if v is not None}
    if isinstance(obj, list | tuple):
        return [_encode(v, float16) for v in obj]
    return obj


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _ND in obj:
            arr = np.frombuffer(obj["data"], dtype=np.dtype(obj[_ND])).reshape(obj["shape"])
            return arr.astype(np.float32) if arr.dtype.kind == "f" else arr
        return {k: _decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    return obj


class RunLogWriter:
    """Streams a run log to a path or a binary file object.

    >>> with RunLogWriter(path, header) as w:
    ...     w.write_packet(packet)
    ...     w.write_truth(truth)
    """

    def __init__(
        self, target: str | Path | BinaryIO, header: RunHeader, *, scan_dtype: str = "float32"
    ) -> None:
        self._own = isinstance(target, str | Path)
        self._raw: BinaryIO = open(target, "wb") if isinstance(target, str | Path) else target  # noqa: SIM115
        self._zw = zstandard.ZstdCompressor(level=3, write_checksum=True).stream_writer(
            self._raw, closefd=False
        )
        self._count = 0
        self._packer = msgpack.Packer(use_bin_type=True)
        self._f16 = scan_dtype == "float16"
        self._write({"t": "header", **header.model_dump(mode="json")})

    def _write(self, record: dict[str, Any]) -> None:
        self._zw.write(self._packer.pack(_encode(record, self._f16)))
        self._count += 1

    def write_packet(self, packet: MeasurementPacket) -> None:
        self._write({"t": "packet", "p": packet.model_dump(mode="python", exclude_none=True)})

    def write_truth(self, truth: GroundTruth) -> None:
        self._write({"t": "truth", "g": truth.model_dump(mode="python")})

    def close(self) -> None:
        self._write({"t": "end", "records": self._count})
        self._zw.close()
        if self._own:
            self._raw.close()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_run_log(
    target: str | Path | BinaryIO, run: RunLog, *, scan_dtype: str = "float32"
) -> None:
    """Write a whole run: header, then packets and truth interleaved by stamp."""
    with RunLogWriter(target, run.header, scan_dtype=scan_dtype) as w:
        truth = sorted(run.truth, key=lambda g: g.stamp_s)
        k = 0
        for p in run.packets:
            while k < len(truth) and truth[k].stamp_s <= p.stamp_s:
                w.write_truth(truth[k])
                k += 1
            w.write_packet(p)
        for g in truth[k:]:
            w.write_truth(g)


# --- decoding -----------------------------------------------------------------------------------


def iter_run_log(
    source: str | Path | IO[bytes],
) -> tuple[RunHeader, Iterator[MeasurementPacket | GroundTruth]]:
    """Open a run log and return its header and a lazy iterator over its records."""
    raw: IO[bytes] = open(source, "rb") if isinstance(source, str | Path) else source  # noqa: SIM115
    name = str(source) if isinstance(source, str | Path) else "<stream>"
    magic = raw.read(4)
    if magic != _ZSTD_MAGIC:
        raise RunLogError(
            f"{name} is not a GPC run log (no zstandard magic): write one with `gpc sim` or "
            "convert a dataset with `gpc replay --dataset`"
        )
    stream = zstandard.ZstdDecompressor().stream_reader(io.BufferedReader(_Prefixed(magic, raw)))
    unpacker = msgpack.Unpacker(stream, raw=False, strict_map_key=True, max_buffer_size=256 << 20)
    try:
        first = _decode(next(unpacker))
    except (StopIteration, zstandard.ZstdError, msgpack.UnpackException, ValueError) as exc:
        raise RunLogError(f"{name}: cannot read the header ({exc}); the file is truncated") from exc
    if not isinstance(first, dict) or first.get("format") != FORMAT_NAME:
        raise RunLogError(f"{name}: the first record is not a {FORMAT_NAME} header")
    if first.get("version") != FORMAT_VERSION:
        raise RunLogError(
            f"{name}: run log version {first.get('version')} is not supported by this GPC "
            f"(reads version {FORMAT_VERSION}); upgrade gpc or re-create the log"
        )
    first.pop("t", None)
    try:
        header = RunHeader.model_validate(first)
    except ValidationError as exc:
        raise RunLogError(f"{name}: malformed header: {exc}") from exc
    return header, _records(unpacker, name, raw if isinstance(source, str | Path) else None)


def _records(
    unpacker: msgpack.Unpacker, name: str, owned: IO[bytes] | None
) -> Iterator[MeasurementPacket | GroundTruth]:
    index = 0
    try:
        for rec in unpacker:
            index += 1
            rec = _decode(rec)
            kind = rec.get("t") if isinstance(rec, dict) else None
            if kind == "packet":
                yield MeasurementPacket.model_validate(rec["p"])
            elif kind == "truth":
                yield GroundTruth.model_validate(rec["g"])
            elif kind == "end":
                if rec.get("records") != index:
                    raise RunLogError(
                        f"{name}: end record counts {rec.get('records')} records, "
                        f"read {index}; the file is corrupt"
                    )
                return
            else:
                raise RunLogError(f"{name}: record {index} has unknown type {kind!r}")
    except ValidationError as exc:
        raise RunLogError(f"{name}: record {index} is malformed: {exc}") from exc
    except (zstandard.ZstdError, msgpack.UnpackException) as exc:
        raise RunLogError(f"{name}: corrupt or truncated after record {index}: {exc}") from exc
    finally:
        if owned is not None:
            owned.close()
    raise RunLogError(
        f"{name}: truncated after record {index} (no end record); the writer did not finish"
    )


def read_run_log(source: str | Path | IO[bytes]) -> RunLog:
    """Read a whole run log into memory."""
    header, records = iter_run_log(source)
    run = RunLog(header=header)
    for rec in records:
        (run.packets if isinstance(rec, MeasurementPacket) else run.truth).append(rec)  # type: ignore[arg-type]
    return run


class _Prefixed(io.RawIOBase):
    """A raw stream that replays the already-consumed magic bytes, then the rest."""

    def __init__(self, prefix: bytes, rest: IO[bytes]) -> None:
        self._prefix, self._rest = prefix, rest

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        if self._prefix:
            n = min(len(b), len(self._prefix))
            b[:n], self._prefix = self._prefix[:n], self._prefix[n:]
            return n
        data = self._rest.read(len(b))
        b[: len(data)] = data
        return len(data)
