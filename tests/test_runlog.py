"""Run log: round trips, compact storage, streaming, and clear errors on bad files."""

from __future__ import annotations

import io

import msgpack
import numpy as np
import pytest
import zstandard

from api.errors import RunLogError
from api.schemas import MeasurementPacket
from gpc_server.runlog import (
    FORMAT_VERSION,
    RunLog,
    iter_run_log,
    read_run_log,
    write_run_log,
)


def _roundtrip(run: RunLog, **kw: str) -> tuple[RunLog, bytes]:
    buf = io.BytesIO()
    write_run_log(buf, run, **kw)
    data = buf.getvalue()
    return read_run_log(io.BytesIO(data)), data


def test_round_trip_keeps_every_packet_and_truth(three_agent_indoor_run: RunLog) -> None:
    run = three_agent_indoor_run
    back, _ = _roundtrip(run)
    assert back.header == run.header
    assert len(back.packets) == len(run.packets)
    assert back.truth == run.truth
    for a, b in zip(run.packets, back.packets, strict=True):
        assert a.model_dump(exclude={"scan"}) == b.model_dump(exclude={"scan"})
        np.testing.assert_array_equal(a.scan.ranges_m, b.scan.ranges_m)


def test_scans_are_stored_as_binary_not_lists(three_agent_indoor_run: RunLog) -> None:
    run = three_agent_indoor_run
    _, f32 = _roundtrip(run)
    _, f16 = _roundtrip(run, scan_dtype="float16")
    raw_scan_bytes = sum(p.scan.ranges_m.nbytes for p in run.packets)
    assert len(f32) < raw_scan_bytes  # compressed binary float32, no JSON text
    assert len(f16) < 0.75 * len(f32)


def test_float16_round_trip_is_within_half_precision(three_agent_indoor_run: RunLog) -> None:
    back, _ = _roundtrip(three_agent_indoor_run, scan_dtype="float16")
    a = three_agent_indoor_run.packets[5].scan.ranges_m
    b = back.packets[5].scan.ranges_m
    assert b.dtype == np.float32
    np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-3)


def test_records_stream_in_arrival_order(three_agent_indoor_run: RunLog) -> None:
    buf = io.BytesIO()
    write_run_log(buf, three_agent_indoor_run)
    buf.seek(0)
    header, records = iter_run_log(buf)
    assert header.meta.dataset == "sim"
    first = next(r for r in records if isinstance(r, MeasurementPacket))
    assert first == three_agent_indoor_run.packets[0]


def test_not_a_run_log_is_refused_with_a_hint() -> None:
    with pytest.raises(RunLogError, match="not a GPC run log"):
        read_run_log(io.BytesIO(b"hello, world"))


def test_truncated_run_log_is_refused(three_agent_indoor_run: RunLog) -> None:
    buf = io.BytesIO()
    write_run_log(buf, three_agent_indoor_run)
    data = buf.getvalue()
    with pytest.raises(RunLogError, match="truncated|corrupt"):
        read_run_log(io.BytesIO(data[: len(data) // 2]))


def test_unknown_version_is_refused() -> None:
    record = {"t": "header", "format": "gpclog", "version": FORMAT_VERSION + 1}
    data = zstandard.ZstdCompressor().compress(msgpack.packb(record))
    with pytest.raises(RunLogError, match="version"):
        read_run_log(io.BytesIO(data))


def test_malformed_packet_is_refused_with_its_index(three_agent_indoor_run: RunLog) -> None:
    buf = io.BytesIO()
    header = three_agent_indoor_run.header.model_dump(mode="json")
    payload = msgpack.packb({"t": "header", **header}) + msgpack.packb(
        {"t": "packet", "p": {"agent_id": "a0", "seq": -1, "stamp_s": 0.0}}
    )
    buf.write(zstandard.ZstdCompressor().compress(payload))
    with pytest.raises(RunLogError, match="record 1"):
        read_run_log(io.BytesIO(buf.getvalue()))
