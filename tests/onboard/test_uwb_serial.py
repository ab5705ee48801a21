"""LinkTrack NodeFrame2/NodeFrame3 parser (circumnav_onboard.uwb_serial)."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pathlib
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

from circumnav_onboard import uwb_serial as us  # noqa: E402

DATA = pathlib.Path(__file__).parent.parent / "data"
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])  # no timing

# ---------------------------------------------------------------------------------------
# strategies: frames whose values lie on the protocol's grid (so decode(encode(f)) == f)

int24 = st.integers(-(1 << 23), (1 << 23) - 1)
u8 = st.integers(0, 255)
u32 = st.integers(0, (1 << 32) - 1)
rssi = u8.map(lambda r: r / -2.0)
f32 = st.floats(width=32, allow_nan=False)
triple = lambda s: st.tuples(s, s, s)  # noqa: E731


@st.composite
def node_records(draw, frame2: bool):
    return us.NodeRecord(draw(u8), draw(u8), draw(int24) / 1000.0, draw(rssi), draw(rssi),
                         draw(u32) if frame2 else None)


@st.composite
def frames(draw, max_nodes: int = 5):
    frame2 = draw(st.booleans())
    nodes = tuple(draw(st.lists(node_records(frame2), max_size=max_nodes)))
    common = dict(role=draw(u8), id=draw(u8), local_time_ms=draw(u32), system_time_ms=draw(u32),
                  voltage_v=draw(st.integers(0, 0xFFFF)) / 1000.0, nodes=nodes)
    if not frame2:
        return us.NodeFrame3(**common)
    return us.NodeFrame2(
        **common, pos_3d_m=draw(triple(int24.map(lambda x: x / 1000.0))),
        vel_3d_mps=draw(triple(int24.map(lambda x: x / 10000.0))),
        eop_3d_m=draw(triple(u8.map(lambda x: x / 100.0))), imu_gyro_3d=draw(triple(f32)),
        imu_acc_3d=draw(triple(f32)), angle_3d_deg=draw(triple(st.integers(-32768, 32767).map(lambda x: x / 100.0))),
        quaternion=draw(st.tuples(f32, f32, f32, f32)))


no_header_garbage = st.binary(max_size=60).map(lambda b: b.replace(b"\x55", b"\x54"))
chunk_sizes = st.lists(st.integers(1, 97), min_size=1, max_size=8)


def feed_in_chunks(parser: us.LinkTrackParser, data: bytes, sizes) -> list:
    out, pos, k = [], 0, 0
    while pos < len(data):
        n = sizes[k % len(sizes)]
        out += parser.feed(data[pos:pos + n])
        pos, k = pos + n, k + 1
    return out


def assert_accounting(parser: us.LinkTrackParser) -> None:
    s = parser.stats
    assert s.bytes_fed == s.bytes_in_frames + s.bytes_skipped + parser.bytes_buffered


# ---------------------------------------------------------------------------------------
# layout (known answers built from the documented offsets, independently of the structs)

def test_fixed_sizes_match_the_reference_layout():
    assert (us._F2_FIXED.size, us._F2_NODE.size) == (119, 13)
    assert (us._F3_FIXED.size, us._F3_NODE.size) == (21, 7)


def _finish(body: bytearray) -> bytes:
    body[2:4] = (len(body) + 1).to_bytes(2, "little")
    return bytes(body + bytes([sum(body) % 256]))


def test_node_frame3_known_answer():
    b = bytearray(21)
    b[0], b[1], b[4], b[5] = 0x55, 0x05, 2, 7
    b[6:10] = (123456).to_bytes(4, "little")  # local_time
    b[10:14] = (987654).to_bytes(4, "little")  # system_time
    b[18:20] = (4987).to_bytes(2, "little")  # voltage mV
    b[20] = 2
    b += bytes([1, 3]) + (2345).to_bytes(3, "little", signed=True) + bytes([161, 150])
    b += bytes([0, 9]) + (-12).to_bytes(3, "little", signed=True) + bytes([0, 255])
    f = us.decode_frame(_finish(b))
    assert isinstance(f, us.NodeFrame3)
    assert (f.role, f.id, f.local_time_ms, f.system_time_ms, f.voltage_v) == (2, 7, 123456, 987654, 4.987)
    assert f.nodes == (us.NodeRecord(1, 3, 2.345, -80.5, -75.0), us.NodeRecord(0, 9, -0.012, 0.0, -127.5))
    assert us.encode_frame(f) == _finish(b)


def test_node_frame2_known_answer():
    b = bytearray(119)
    b[0], b[1], b[4], b[5] = 0x55, 0x04, 0, 4
    b[6:10] = (5000).to_bytes(4, "little")  # system_time
    b[10:13] = bytes([5, 6, 12])  # eop
    b[13:22] = b"".join(v.to_bytes(3, "little", signed=True) for v in (1500, -2500, 300))  # pos mm
    b[22:31] = b"".join(v.to_bytes(3, "little", signed=True) for v in (4189, -12, 0))  # vel
    b[40:52] = np.array([0.5, -0.25, 2.0], "<f4").tobytes()  # gyro
    b[52:64] = np.array([0.0, 1.0, 9.8125], "<f4").tobytes()  # acc
    b[76:82] = np.array([50, -25, 9100], "<i2").tobytes()  # angle deg*100
    b[82:98] = np.array([0.5, 0.5, -0.5, 0.5], "<f4").tobytes()  # quaternion
    b[102:106] = (4990).to_bytes(4, "little")  # local_time
    b[116:118] = (5012).to_bytes(2, "little")
    b[118] = 1
    b += bytes([1, 2]) + (-7000).to_bytes(3, "little", signed=True) + bytes([160, 150])
    b += (4999).to_bytes(4, "little") + b"\x00\x00"
    f = us.decode_frame(_finish(b))
    assert isinstance(f, us.NodeFrame2)
    assert (f.role, f.id, f.system_time_ms, f.local_time_ms, f.voltage_v) == (0, 4, 5000, 4990, 5.012)
    assert f.eop_3d_m == (0.05, 0.06, 0.12) and f.pos_3d_m == (1.5, -2.5, 0.3)
    assert f.vel_3d_mps == (0.4189, -0.0012, 0.0) and f.angle_3d_deg == (0.5, -0.25, 91.0)
    assert f.imu_gyro_3d == (0.5, -0.25, 2.0) and f.imu_acc_3d == (0.0, 1.0, 9.8125)
    assert f.quaternion == (0.5, 0.5, -0.5, 0.5)
    assert f.nodes == (us.NodeRecord(1, 2, -7.0, -80.0, -75.0, 4999),)
    assert us.encode_frame(f) == _finish(b)


def test_decode_frame_rejects_bad_frames():
    good = us.encode_frame(us.NodeFrame3(2, 0, 1, 2, 5.0, (us.NodeRecord(0, 1, 1.0),)))
    assert us.decode_frame(good) is not None
    assert us.decode_frame(good[:-1]) is None
    assert us.decode_frame(good + b"\x00") is None
    assert us.decode_frame(b"\x54" + good[1:]) is None
    bad_sum = bytearray(good)
    bad_sum[-1] ^= 1
    assert us.decode_frame(bytes(bad_sum)) is None
    bad_count = bytearray(good)  # count 2 with one node's bytes, checksum fixed up
    bad_count[20] = 2
    bad_count[-1] = sum(bad_count[:-1]) % 256
    assert us.decode_frame(bytes(bad_count)) is None
    assert us.decode_frame(b"") is None


def test_encoder_refuses_values_that_do_not_fit():
    with pytest.raises(ValueError):
        us.encode_frame(us.NodeFrame3(0, 0, 0, 0, 5.0, (us.NodeRecord(0, 1, 9000.0),)))
    with pytest.raises(ValueError):
        us.encode_frame(us.NodeFrame3(0, 0, 0, 0, 5.0, (us.NodeRecord(0, 1, 1.0, fp_rssi_dbm=3.0),)))
    with pytest.raises(ValueError):
        us.encode_frame(us.NodeFrame3(0, 0, 0, 0, 5.0, tuple(us.NodeRecord(0, 1, 1.0) for _ in range(256))))
    with pytest.raises(ValueError):
        us.encode_frame(us.NodeFrame3(0, 256, 0, 0, 5.0, ()))
    with pytest.raises(TypeError):
        us.encode_frame("frame")


def test_largest_frames_parse():
    nodes = tuple(us.NodeRecord(1, j, j / 1000.0, -10.0, -20.0, j) for j in range(255))
    nodes3 = tuple(dataclasses.replace(n, system_time_ms=None) for n in nodes)
    for f in (us.NodeFrame2(0, 0, 0, 0, 5.0, nodes), us.NodeFrame3(0, 0, 0, 0, 5.0, nodes3)):
        raw = us.encode_frame(f)
        assert len(raw) == (3435 if isinstance(f, us.NodeFrame2) else 1807)
        parser = us.LinkTrackParser()
        assert parser.feed(raw) == [f]


# ---------------------------------------------------------------------------------------
# properties

@FAST
@given(frames())
def test_encode_decode_round_trip(frame):
    raw = us.encode_frame(frame)
    back = us.decode_frame(raw)
    assert back == frame and back.raw == raw


@FAST
@given(st.binary(max_size=600), chunk_sizes)
def test_arbitrary_bytes_never_raise_and_are_chunking_invariant(data, sizes):
    chunked = us.LinkTrackParser()
    got = feed_in_chunks(chunked, data, sizes)
    assert_accounting(chunked)
    whole = us.LinkTrackParser()
    assert whole.feed(data) == got and whole.stats == chunked.stats
    assert whole.bytes_buffered == chunked.bytes_buffered
    pos = 0  # every frame is a span of the input, in order, not overlapping
    for f in got:
        at = data.find(f.raw, pos)
        assert at >= 0 and us.decode_frame(f.raw) == f
        pos = at + len(f.raw)
    got += chunked.flush()
    assert chunked.bytes_buffered == 0
    assert_accounting(chunked)


@FAST
@given(st.lists(st.tuples(no_header_garbage, frames(max_nodes=4)), max_size=6), no_header_garbage, chunk_sizes)
def test_frames_between_garbage_are_all_recovered(pieces, tail, sizes):
    # sound: garbage holds no 0x55, so no candidate can start in it and swallow a frame
    stream, expected, garbage = b"", [], 0
    for junk, frame in pieces:
        raw = us.encode_frame(frame)
        stream += junk + raw
        expected.append((frame, raw))
        garbage += len(junk)
    stream += tail
    garbage += len(tail)
    parser = us.LinkTrackParser()
    got = feed_in_chunks(parser, stream, sizes)
    assert [f for f, _ in expected] == got
    assert [raw for _, raw in expected] == [f.raw for f in got]
    s = parser.stats
    assert s.bytes_skipped == garbage and s.bytes_in_frames == len(stream) - garbage
    assert parser.bytes_buffered == 0 and s.rejected_total == 0
    assert s.frames_ok["NodeFrame2"] == sum(isinstance(f, us.NodeFrame2) for f, _ in expected)
    assert s.frames_ok["NodeFrame3"] == sum(isinstance(f, us.NodeFrame3) for f, _ in expected)
    assert_accounting(parser)


header_rich_garbage = st.lists(st.sampled_from([0x55, 0x04, 0x05, 0x00, 0x01, 0x16, 0xFF]) | u8,
                               max_size=60).map(bytes)


@FAST
@given(st.lists(st.tuples(header_rich_garbage, frames(max_nodes=3)), max_size=6), header_rich_garbage, chunk_sizes)
def test_frames_in_header_rich_garbage_are_recovered_or_covered(pieces, tail, sizes):
    # sound superset form: a rejected candidate skips one byte only, so an embedded frame can
    # be missed only when a frame accepted from garbage (chance checksum) covers its start
    stream, starts = b"", []
    for junk, frame in pieces:
        stream += junk
        starts.append(len(stream))
        stream += us.encode_frame(frame)
    stream += tail
    parser = us.LinkTrackParser()
    got = feed_in_chunks(parser, stream, sizes) + parser.flush()
    spans, pos = [], 0
    for f in got:
        at = stream.find(f.raw, pos)
        assert at >= 0
        spans.append((at, at + len(f.raw)))
        pos = at + len(f.raw)
    for o, (_, frame) in zip(starts, pieces):
        hit = [k for k, (a, b) in enumerate(spans) if a == o]
        assert (hit and got[hit[0]] == frame) or any(a < o < b for a, b in spans)
    assert parser.bytes_buffered == 0
    assert_accounting(parser)


def _valid_frame_starts_in(stream: bytes, end: int) -> bool:
    """Whether a valid frame (of its declared length) starts at some 0x55 before ``end``."""
    for i in range(min(end, len(stream) - 3)):
        if stream[i] == 0x55:
            length = stream[i + 2] | stream[i + 3] << 8
            if us.decode_frame(stream[i:i + length]) is not None:
                return True
    return False


@FAST
@given(frames(max_nodes=3), st.integers(4, 200), frames(max_nodes=3))
def test_a_truncated_frame_does_not_hide_the_next(first, cut, second):
    a, b = us.encode_frame(first), us.encode_frame(second)
    cut = min(cut, len(a) - 1)
    head = a[:cut]
    if _valid_frame_starts_in(head + b, len(head)):  # rare: the bytes really hold a frame there
        return
    parser = us.LinkTrackParser()
    got = parser.feed(head + b) + parser.flush()
    assert got[-1] == second and got[-1].raw == b
    # the cut frame is rejected and counted (as truncated, a checksum failure, or -- when the
    # bytes spanning into the next frame happen to sum to a valid checksum -- a node-count
    # mismatch), and its bytes, only its bytes, are skipped
    assert parser.stats.rejected_total >= 1, parser.stats
    assert parser.stats.bytes_skipped == len(head) and parser.stats.bytes_in_frames == len(b), parser.stats
    assert_accounting(parser)


def test_partial_frame_waits_and_completes_byte_by_byte():
    f = us.NodeFrame2(0, 1, 10, 20, 5.0, (us.NodeRecord(0, 2, 3.0, -50.0, -50.0, 19),))
    raw = us.encode_frame(f)
    parser = us.LinkTrackParser()
    out = [parser.feed(raw[i:i + 1]) for i in range(len(raw))]
    assert all(o == [] for o in out[:-1]) and out[-1] == [f]
    assert parser.bytes_buffered == 0


def test_flush_counts_a_frame_cut_by_the_end_of_the_stream():
    f = us.NodeFrame3(0, 1, 10, 20, 5.0, (us.NodeRecord(0, 2, 3.0),))
    raw = us.encode_frame(f)
    parser = us.LinkTrackParser()
    assert parser.feed(raw + raw[:-3]) == [f]
    assert parser.bytes_buffered == len(raw) - 3
    assert parser.flush() == []
    assert parser.stats.truncated == 1 and parser.bytes_buffered == 0
    assert_accounting(parser)


def test_flush_recovers_a_frame_behind_a_stuck_candidate():
    f = us.NodeFrame3(0, 1, 10, 20, 5.0, (us.NodeRecord(0, 2, 3.0),))
    raw = us.encode_frame(f)
    fake = bytes([0x55, 0x05]) + (21 + 7 * 100 + 1).to_bytes(2, "little")  # declares 100 nodes
    parser = us.LinkTrackParser()
    assert parser.feed(fake + raw) == []  # waiting for the long candidate
    assert parser.flush() == [f]
    assert parser.stats.truncated == 1
    assert_accounting(parser)


def test_length_rejections_are_counted():
    parser = us.LinkTrackParser()
    parser.feed(bytes([0x55, 0x04, 0xFF, 0xFF]))  # above 255 nodes
    parser.feed(bytes([0x55, 0x05, 0x05, 0x00]))  # shorter than the fixed part
    parser.feed(bytes([0x55, 0x05, 23, 0x00]))  # off the 7-byte node stride
    good = us.encode_frame(us.NodeFrame3(2, 0, 1, 2, 5.0, (us.NodeRecord(0, 1, 1.0),)))
    bad_count = bytearray(good)  # declares 2 nodes in a 1-node length, checksum fixed up
    bad_count[20] = 2
    bad_count[-1] = sum(bad_count[:-1]) % 256
    assert parser.feed(bytes(bad_count)) == []
    s = parser.stats
    assert (s.oversized, s.bad_length, s.count_mismatch) == (1, 2, 1)
    assert_accounting(parser)


# ---------------------------------------------------------------------------------------
# the recorded stream

def test_recorded_stream():
    data = (DATA / "linktrack_stream.bin").read_bytes()
    manifest = json.loads((DATA / "linktrack_stream.json").read_text())
    assert len(data) == manifest["size"] < 50_000
    parser = us.LinkTrackParser()
    got = list(us.iter_frames(io.BytesIO(data), parser=parser, chunk_size=61))
    intact = manifest["intact"]
    assert [f.raw for f in got] == [data[e["offset"]:e["offset"] + e["length"]] for e in intact]
    assert [f.kind for f in got] == [e["type"] for e in intact]
    assert all(us.decode_frame(f.raw) == f for f in got)
    s = parser.stats
    assert s.frames_ok == {k: sum(e["type"] == k for e in intact) for k in ("NodeFrame2", "NodeFrame3")}
    assert s.checksum_failures == len(manifest["flipped"]) and s.truncated == len(manifest["truncated"])
    assert s.rejected_total == len(manifest["flipped"]) + len(manifest["truncated"])
    assert s.bytes_in_frames == sum(e["length"] for e in intact)
    assert s.bytes_fed == len(data) == s.bytes_in_frames + s.bytes_skipped and parser.bytes_buffered == 0

    rs = us.ranges_from_frames(got)
    assert rs.pairs.tolist() == [[0, 1], [0, 2], [0, 3]]
    assert rs.distance_m.shape == (len(got), 3) and np.all(np.diff(rs.time_s) > 0)
    reported = np.isfinite(rs.distance_m)
    assert reported.sum() == sum(len(f.nodes) for f in got) and 0 < (~reported).sum() < 0.2 * reported.size
    assert np.all((rs.distance_m[reported] > 0.5) & (rs.distance_m[reported] < 6.0))


# ---------------------------------------------------------------------------------------
# ranges and readers

def test_ranges_from_frames_marks_missing_nodes_nan():
    f0 = us.NodeFrame3(0, 0, 5, 1000, 5.0, (us.NodeRecord(0, 1, 1.5), us.NodeRecord(0, 2, 2.5)))
    f1 = us.NodeFrame2(0, 0, 6, 1010, 5.0, (us.NodeRecord(0, 2, 2.6, system_time_ms=1009),))
    f2 = us.NodeFrame3(0, 1, 7, 1020, 5.0, (us.NodeRecord(0, 0, 1.4),))
    rs = us.ranges_from_frames([f0, f1, f2])
    assert rs.pairs.tolist() == [[0, 1], [0, 2], [1, 0]]
    np.testing.assert_array_equal(rs.time_s, [1.0, 1.01, 1.02])
    np.testing.assert_array_equal(rs.distance_m, [[1.5, 2.5, np.nan], [np.nan, 2.6, np.nan], [np.nan, np.nan, 1.4]])
    chosen = us.ranges_from_frames([f0, f1, f2], pairs=[(0, 2), (0, 3)], clock="local")
    np.testing.assert_array_equal(chosen.time_s, [0.005, 0.006, 0.007])
    np.testing.assert_array_equal(chosen.distance_m, [[2.5, np.nan], [2.6, np.nan], [np.nan, np.nan]])
    empty = us.ranges_from_frames([])
    assert empty.distance_m.shape == (0, 0) and empty.pairs.shape == (0, 2)


def test_serial_reader_on_a_loopback_port():
    serial = pytest.importorskip("serial")
    fs = [us.NodeFrame3(2, 0, k, 10 * k, 5.0, (us.NodeRecord(0, 1, 1.0 + k / 1000),)) for k in range(20)]
    port = serial.serial_for_url("loop://", baudrate=us.DEFAULT_BAUDRATE, timeout=0.05)
    try:
        port.write(b"\x00\x55garbage" + b"".join(us.encode_frame(f) for f in fs))
        parser = us.LinkTrackParser()
        got = list(us.read_serial_frames(port, parser=parser, max_frames=20, max_idle_s=60.0))  # a hang only
        assert got == fs and port.is_open  # a port passed in is left open
        assert parser.stats.bytes_skipped == 9
    finally:
        port.close()
    assert list(us.read_serial_frames("loop://", timeout_s=0.01, max_idle_s=0.05)) == []


def test_serial_range_source_on_a_pty():
    """The runtime's UWB input reads a (pseudo-)serial port without blocking and maps LinkTrack
    ids to agents; garbage between frames and other modules' frames are skipped."""
    import os as _os

    master, slave = _os.openpty()
    src = us.SerialRangeSource(_os.ttyname(slave), module_id=1, agents={2: 1, 3: 2})
    try:
        assert src.poll() == []  # nothing there: returns at once
        own = us.NodeFrame3(role=1, id=1, local_time_ms=5, system_time_ms=5, voltage_v=5.0,
                            nodes=(us.NodeRecord(2, 2, 3.125), us.NodeRecord(2, 3, 4.5), us.NodeRecord(2, 9, 1.0)))
        other = us.NodeFrame3(role=1, id=7, local_time_ms=5, system_time_ms=5, voltage_v=5.0,
                              nodes=(us.NodeRecord(2, 2, 8.0),))
        _os.write(master, b"\x00\x55garbage" + us.encode_frame(own) + us.encode_frame(other))
        got, deadline = [], time.monotonic() + 60.0  # only a hang reaches it (the pty hands bytes on at once)
        while (len(got) < 2 or src.counts["other_module"] < 1) and time.monotonic() < deadline:
            got += src.poll()
            time.sleep(0.01)
        assert got == [(1, 3.125), (2, 4.5)]
        assert src.counts["unknown_node"] == 1 and src.counts["other_module"] == 1
    finally:
        src.close()
        _os.close(master)
        _os.close(slave)
