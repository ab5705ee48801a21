"""Tests of the onboard flight log (onboard/circumnav_onboard/flightlog.py)."""

import itertools
import math
import os
import subprocess
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from circumnav_onboard import flightlog as F  # noqa: E402

DTYPES = [np.float64, np.float32, np.int32, np.int64, np.bool_, np.uint8]
_counter = itertools.count()


def same(a, b):
    """Bit-exact equality of two arrays (dtype, shape and bytes)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def records_equal(got, want):
    """got: Records read back; want: (kind, arrays, meta) as written."""
    assert len(got) == len(want)
    for r, (kind, arrays, meta) in zip(got, want):
        assert r.kind == kind
        assert r.meta == meta
        assert list(r.arrays) == list(arrays)
        for k, v in arrays.items():
            assert same(r.arrays[k], v), k


def sample_records(n, rng, big=False):
    out = []
    for k in range(n):
        arrays = {
            "x_rel": rng.normal(size=(3, 4)),
            "P_rel": rng.normal(size=(3, 4, 4)) if big else rng.normal(size=(2, 2)),
            "theta": np.float64(rng.normal()),
            "ids": np.arange(3, dtype=np.int32) + k,
            "seen": np.array([True, False, k % 2 == 0]),
            "img": rng.integers(0, 255, size=5, dtype=np.uint8),
            "f32": rng.normal(size=2).astype(np.float32),
        }
        out.append((("predict", "update", "event")[k % 3], arrays, {"k": k, "t_wall": 1000.0 + 0.1 * k}))
    return out


def write_log(path, recs, header=None):
    offsets = []
    with F.FlightLogWriter(path, {"agent": 1} if header is None else header) as w:
        for kind, arrays, meta in recs:
            offsets.append(os.path.getsize(path))
            w.write(kind, arrays, meta)
    offsets.append(os.path.getsize(path))
    return offsets  # record i spans offsets[i] .. offsets[i + 1]


# -- exact round trip -------------------------------------------------------------------------

@st.composite
def array_dicts(draw):
    n = draw(st.integers(0, 6))
    out = {}
    for i in range(n):
        dt = np.dtype(draw(st.sampled_from(DTYPES)))
        order = draw(st.sampled_from(["<", ">"])) if dt.itemsize > 1 else "|"
        shape = draw(hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4))
        if dt.kind == "f":  # every bit pattern: NaN payloads, -0.0, inf, subnormals
            bits = draw(hnp.arrays(np.dtype(f"u{dt.itemsize}"), shape))
            a = bits.view(dt)
        else:
            a = draw(hnp.arrays(dt, shape))
        if order == ">":
            a = a.astype(a.dtype.newbyteorder(">"))
        out[f"a{i}_{draw(st.text('abcXYZ_.', max_size=5))}"] = a
    return out


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(recs=st.lists(array_dicts(), min_size=1, max_size=4),
       meta=st.dictionaries(st.text(max_size=5), st.one_of(st.integers(-2**62, 2**62), st.floats(allow_nan=False),
                                                            st.text(max_size=5), st.booleans(), st.none()),
                            max_size=4))
def test_round_trip_all_dtypes_and_shapes(tmp_path_factory, recs, meta):
    path = tmp_path_factory.getbasetemp() / f"rt{next(_counter)}.cnlog"
    write_log(path, [("predict", r, meta) for r in recs])
    log = F.read_flight_log(path)
    assert (log.skipped_bytes, log.corrupt_records, log.truncated) == (0, 0, False)
    assert len(log.records) == len(recs)
    for r, want in zip(log.records, recs):
        assert r.meta == meta and list(r.arrays) == list(want)
        for k, v in want.items():
            got = r.arrays[k]
            assert got.shape == v.shape and got.dtype == v.dtype.newbyteorder("<")
            # the same values, bit for bit (big-endian input comes back little-endian)
            assert got.tobytes() == v.astype(v.dtype.newbyteorder("<")).tobytes()


def test_special_float_bits_and_scalars(tmp_path):
    f64 = np.array([0x7FF8000000000001, 0xFFF0000000000ABC, 0x7FF0000000000000, 0x8000000000000000,
                    0x0000000000000001, 0x7FFFFFFFFFFFFFFF], dtype=np.uint64).view(np.float64)
    f32 = np.array([0x7FC00001, 0xFF800123, 0x80000000, 0x00000001], dtype=np.uint32).view(np.float32)
    arrays = {"f64": f64, "f32": f32, "neg0": -0.0, "py_float": 0.1, "py_int": -(2 ** 62), "py_bool": True,
              "np_f32": np.float32(1.5), "zero_d": np.array(np.nan), "empty": np.zeros((0, 3)),
              "list": [1.0, 2.0, 3.0], "nested": [[1, 2], [3, 4]], "u64": np.uint64(2 ** 64 - 1),
              "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
              "strided": np.arange(10.0)[::3], "transposed": np.arange(6).reshape(2, 3).T}
    p = tmp_path / "s.cnlog"
    write_log(p, [("init", arrays, {})])
    (r,) = F.read_flight_log(p).records
    for k in ("f64", "f32", "empty", "fortran", "strided", "transposed"):
        assert same(r.arrays[k], np.ascontiguousarray(arrays[k])), k
    assert same(r.arrays["neg0"], np.float64(-0.0)) and math.copysign(1, r.arrays["neg0"]) < 0
    assert same(r.arrays["py_float"], np.float64(0.1)) and same(r.arrays["py_int"], np.int64(-(2 ** 62)))
    assert same(r.arrays["py_bool"], np.bool_(True)) and same(r.arrays["np_f32"], np.float32(1.5))
    assert same(r.arrays["zero_d"], np.array(np.nan)) and r.arrays["zero_d"].shape == ()
    assert same(r.arrays["list"], np.array([1.0, 2.0, 3.0])) and same(r.arrays["nested"], np.array([[1, 2], [3, 4]]))
    assert same(r.arrays["u64"], np.uint64(2 ** 64 - 1))
    assert r.arrays["f64"].flags.writeable  # arrays are the caller's to modify


def test_header_meta_and_index_fields(tmp_path, monkeypatch):
    """The header and meta round-trip as JSON; the index gives seq, the writer's time.time() at
    each write (a fake clock here: exact values) and the record's offset."""
    from circumnav_onboard import flightlog_format as FF

    p = tmp_path / "h.cnlog"
    header = {"manifest_sha256": "ab" * 32, "agent_id": 3, "start_time": 1718000000.25,
              "nested": {"gains": [1.0, 2.5], "np": np.float32(0.5)}}
    stamps = iter([1718000001.125, 1718000002.0625])
    monkeypatch.setattr(FF, "time", type("FakeTime", (), {"time": staticmethod(lambda: next(stamps))}))
    with F.FlightLogWriter(p, header) as w:
        assert not w.appended and w.header["nested"]["np"] == 0.5
        w.write("predict", {"x": 1.0}, {"k": np.int64(7), "nan": float("nan"), "v": np.array([1.0, 2.0])})
        w.write("update", {}, None)
        assert w.records_written == 2 and w.bytes_written == os.path.getsize(p) - 20 - len(
            F._encode_json_mapping("header", header).encode())
    log = F.read_flight_log(p)
    assert log.header == {"manifest_sha256": "ab" * 32, "agent_id": 3, "start_time": 1718000000.25,
                          "nested": {"gains": [1.0, 2.5], "np": 0.5}}
    a, b = log.records
    assert a.meta["k"] == 7 and math.isnan(a.meta["nan"]) and a.meta["v"] == [1.0, 2.0]
    assert (a.seq, b.seq) == (0, 1) and (a.t_write, b.t_write) == (1718000001.125, 1718000002.0625)
    assert b.meta == {} and b.arrays == {}
    assert a.offset == 20 + len(F._encode_json_mapping("header", header).encode())
    assert [r.kind for r in log.of_kind("update")] == ["update"]


def test_byte_layout_matches_docstring(tmp_path):
    p = tmp_path / "layout.cnlog"
    with F.FlightLogWriter(p, {"a": 1}) as w:
        w.write("predict", {"x": np.array([1.0, -2.0]), "i": np.int32(5)}, {"k": 1})
    raw = p.read_bytes()
    import json
    import struct
    import zlib
    assert raw[:8] == b"\x89CNAVLG\n"
    version, flags, n, crc = struct.unpack_from("<HHII", raw, 8)
    blob = raw[20:20 + n]
    assert (version, flags, json.loads(blob), zlib.crc32(blob)) == (1, 0, {"a": 1}, crc)
    r = raw[20 + n:]
    magic, kind, length, pcrc, hcrc = struct.unpack_from("<4s12sIII", r, 0)
    assert magic == b"\xd3CNR" and kind == b"predict".ljust(12, b"\0") and len(r) == 28 + length
    assert zlib.crc32(r[:24]) == hcrc and zlib.crc32(r[28:]) == pcrc
    (j,) = struct.unpack_from("<I", r, 28)
    index = json.loads(r[32:32 + j])
    assert index["meta"] == {"k": 1} and index["n"] == 0
    assert index["arrays"] == [["x", "<f8", [2], 0], ["i", "<i4", [], 16]]
    data = r[32 + j:]
    assert data == np.array([1.0, -2.0]).tobytes() + np.int32(5).tobytes()


# -- crash mid-write, corruption ---------------------------------------------------------------

def test_truncated_at_every_byte_of_the_last_record(tmp_path):
    rng = np.random.default_rng(1)
    recs = sample_records(6, rng)
    src = tmp_path / "full.cnlog"
    offs = write_log(src, recs)
    raw = src.read_bytes()
    start, end = offs[-2], offs[-1]
    cut_path = tmp_path / "cut.cnlog"
    for cut in range(start, end + 1):
        cut_path.write_bytes(raw[:cut])
        log = F.read_flight_log(cut_path)
        if cut == end:
            records_equal(log.records, recs)
            assert (log.skipped_bytes, log.truncated, log.corrupt_records) == (0, False, 0)
        else:
            records_equal(log.records, recs[:-1])
            assert log.skipped_bytes == cut - start
            assert log.truncated == (cut > start) and log.corrupt_records == 0
        # the streaming reader agrees
        stats = F.ReadStats()
        assert len(list(F.iter_records(cut_path, stats))) == len(log.records)
        assert (stats.skipped_bytes, stats.truncated) == (log.skipped_bytes, log.truncated)


def test_truncated_at_random_offsets_of_a_big_log(tmp_path):
    rng = np.random.default_rng(2)
    recs = sample_records(40, rng, big=True)
    src = tmp_path / "big.cnlog"
    offs = write_log(src, recs)
    raw = src.read_bytes()
    p = tmp_path / "cut.cnlog"
    for cut in rng.integers(offs[0], offs[-1], size=60):
        p.write_bytes(raw[:cut])
        log = F.read_flight_log(p)
        n_full = int(np.searchsorted(offs, cut, side="right")) - 1
        records_equal(log.records, recs[:n_full])
        assert log.skipped_bytes == cut - offs[n_full] and log.corrupt_records == 0
        assert log.truncated == (cut != offs[n_full])


def test_truncated_file_header_is_refused(tmp_path):
    src = tmp_path / "h.cnlog"
    offs = write_log(src, sample_records(1, np.random.default_rng(3)))
    raw = src.read_bytes()
    p = tmp_path / "cut.cnlog"
    for cut in range(0, offs[0]):
        p.write_bytes(raw[:cut])
        with pytest.raises(F.FlightLogError, match="cut.cnlog"):
            F.read_flight_log(p)
    p.write_bytes(raw[:offs[0]])
    log = F.read_flight_log(p)
    assert log.records == [] and log.header == {"agent": 1} and not log.truncated


def test_flipped_byte_in_a_middle_record(tmp_path):
    rng = np.random.default_rng(4)
    recs = sample_records(5, rng)
    src = tmp_path / "ok.cnlog"
    offs = write_log(src, recs)
    raw = src.read_bytes()
    victim = 2
    p = tmp_path / "bad.cnlog"
    for pos in range(offs[victim], offs[victim + 1]):
        bad = bytearray(raw)
        bad[pos] ^= 1 << (pos % 8)
        p.write_bytes(bytes(bad))
        log = F.read_flight_log(p)
        records_equal(log.records, recs[:victim] + recs[victim + 1:])
        assert log.corrupt_records == 1 and not log.truncated
        assert log.skipped_bytes == offs[victim + 1] - offs[victim]


def test_flipped_byte_in_the_last_record_is_corrupt_not_truncated(tmp_path):
    recs = sample_records(3, np.random.default_rng(5))
    src = tmp_path / "ok.cnlog"
    offs = write_log(src, recs)
    bad = bytearray(src.read_bytes())
    bad[offs[-2] + 40] ^= 0xFF
    src.write_bytes(bytes(bad))
    log = F.read_flight_log(src)
    records_equal(log.records, recs[:-1])
    assert (log.corrupt_records, log.truncated, log.skipped_bytes) == (1, False, offs[-1] - offs[-2])


def test_garbage_between_records_and_fake_magics(tmp_path):
    recs = sample_records(4, np.random.default_rng(6))
    src = tmp_path / "ok.cnlog"
    offs = write_log(src, recs)
    raw = src.read_bytes()
    garbage = b"\xd3CNR" + b"junk" * 10 + b"\xd3CN" + b"\xd3CNR" * 3 + bytes(range(256))
    p = tmp_path / "g.cnlog"
    p.write_bytes(raw[:offs[2]] + garbage + raw[offs[2]:] + garbage)
    log = F.read_flight_log(p)
    records_equal(log.records, recs)
    assert log.corrupt_records == 2 and log.skipped_bytes == 2 * len(garbage) and not log.truncated
    # garbage then a torn record at the end: the garbage is one corrupt run, the tail truncated
    p.write_bytes(raw[:offs[3]] + garbage + raw[offs[3]:offs[4] - 5])
    log = F.read_flight_log(p)
    records_equal(log.records, recs[:3])
    assert log.corrupt_records == 1 and log.truncated
    assert log.skipped_bytes == len(garbage) + offs[4] - 5 - offs[3]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(junk=st.binary(max_size=600), flips=st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(1, 255)),
                                                   max_size=6),
       cut=st.integers(0, 10 ** 6))
def test_random_damage_never_raises_and_returns_only_real_records(tmp_path_factory, junk, flips, cut):
    base = tmp_path_factory.getbasetemp()
    src = base / "damage_src.cnlog"
    if not src.exists():
        write_log(src, sample_records(6, np.random.default_rng(7)))
    recs = sample_records(6, np.random.default_rng(7))
    raw = src.read_bytes()
    hdr = 20 + len(b'{"agent":1}')
    body = bytearray(raw[hdr:] + junk)
    for pos, x in flips:
        body[pos % len(body)] ^= x
    body = body[:max(1, cut % (len(body) + 1))]
    p = base / f"damage{next(_counter)}.cnlog"
    p.write_bytes(raw[:hdr] + bytes(body))
    log = F.read_flight_log(p)
    assert log.skipped_bytes <= len(body)
    wanted = {(k, m["k"]): a for k, a, m in recs}
    for r in log.records:  # whatever comes back is a record that was written, bit for bit
        a = wanted[(r.kind, r.meta["k"])]
        assert all(same(r.arrays[n], v) for n, v in a.items())
    p.unlink()


def test_crash_then_reopen_and_append(tmp_path):
    rng = np.random.default_rng(8)
    recs = sample_records(4, rng)
    p = tmp_path / "c.cnlog"
    offs = write_log(p, recs)
    with open(p, "r+b") as f:  # the process died in the middle of the last write
        f.truncate(offs[-1] - 7)
    more = sample_records(3, np.random.default_rng(9))
    with F.FlightLogWriter(p, {"agent": 99}) as w:
        assert w.appended and w.header == {"agent": 1}
        for kind, arrays, meta in more:
            w.write(kind, arrays, meta)
    log = F.read_flight_log(p)
    records_equal(log.records, recs[:-1] + more)
    assert log.corrupt_records == 1 and not log.truncated
    assert log.skipped_bytes == offs[-1] - 7 - offs[-2]
    assert [r.seq for r in log.records] == [0, 1, 2, 0, 1, 2]


# -- append, refusal, errors ----------------------------------------------------------------

def test_append_reopen_keeps_earlier_records(tmp_path):
    rng = np.random.default_rng(10)
    a, b = sample_records(3, rng), sample_records(2, rng)
    p = tmp_path / "a.cnlog"
    write_log(p, a, header={"session": 1})
    with F.FlightLogWriter(p, {"session": 2}) as w:
        assert w.appended and w.header == {"session": 1}
        for kind, arrays, meta in b:
            w.write(kind, arrays, meta)
    log = F.read_flight_log(p)
    records_equal(log.records, a + b)
    assert log.header == {"session": 1} and (log.corrupt_records, log.skipped_bytes) == (0, 0)


def test_empty_existing_file_gets_a_header(tmp_path):
    p = tmp_path / "e.cnlog"
    p.write_bytes(b"")
    with F.FlightLogWriter(p, {"x": 1}) as w:
        assert not w.appended
        w.write("init", {"a": 1.0})
    assert F.read_flight_log(p).header == {"x": 1}


def test_not_a_flight_log_is_refused(tmp_path):
    p = tmp_path / "notes.txt"
    p.write_bytes(b"hello, this is not a flight log\n" * 4)
    before = p.read_bytes()
    with pytest.raises(ValueError, match="notes.txt.*not a circumnav flight log"):
        F.FlightLogWriter(p, {})
    assert p.read_bytes() == before  # untouched
    with pytest.raises(F.FlightLogError, match="notes.txt.*not a circumnav flight log"):
        F.read_flight_log(p)
    with pytest.raises(FileNotFoundError, match="missing.cnlog"):
        F.read_flight_log(tmp_path / "missing.cnlog")
    (tmp_path / "empty.cnlog").write_bytes(b"")
    with pytest.raises(F.FlightLogError, match="empty.cnlog: empty file"):
        F.read_flight_log(tmp_path / "empty.cnlog")
    # a future version, unknown flags, a damaged header blob
    good = tmp_path / "g.cnlog"
    write_log(good, [])
    raw = bytearray(good.read_bytes())
    for patch, msg in (((8, 2), "version 2"), ((10, 1), "flags"), ((21, 0x41), "CRC")):
        bad = bytearray(raw)
        bad[patch[0]] = patch[1]
        (tmp_path / "v.cnlog").write_bytes(bytes(bad))
        with pytest.raises(F.FlightLogError, match=f"v.cnlog.*{msg}"):
            F.read_flight_log(tmp_path / "v.cnlog")
        with pytest.raises(ValueError, match="v.cnlog"):
            F.FlightLogWriter(tmp_path / "v.cnlog", {})


def test_unstorable_values_name_the_field_and_write_nothing(tmp_path):
    p = tmp_path / "w.cnlog"
    with F.FlightLogWriter(p, {}) as w:
        size = os.path.getsize(p)
        cases = [
            (TypeError, "'obj'", ("predict", {"ok": 1.0, "obj": np.array([object()])}, None)),
            (TypeError, "'s'", ("predict", {"s": "text"}, None)),
            (TypeError, "'none'", ("predict", {"none": None}, None)),
            (ValueError, "'ragged'", ("predict", {"ragged": [[1.0], [2.0, 3.0]]}, None)),
            (ValueError, "'big'", ("predict", {"big": 2 ** 70}, None)),
            (TypeError, "'rec'", ("predict", {"rec": np.zeros(2, dtype=[("a", "f8")])}, None)),
            (TypeError, "array name", ("predict", {3: 1.0}, None)),
            (TypeError, "meta field 'bad'", ("predict", {}, {"k": 1, "bad": object()})),
            (TypeError, "meta key", ("predict", {}, {(1, 2): 1})),
            (ValueError, "kind", ("", {}, None)),
            (ValueError, "kind", ("a kind with spaces", {}, None)),
            (ValueError, "kind", ("much_too_long_kind", {}, None)),
            (TypeError, "kind", (7, {}, None)),
            (TypeError, "arrays must be a mapping", ("predict", [1.0], None)),
        ]
        for exc, msg, args in cases:
            with pytest.raises(exc, match=msg):
                w.write(*args)
        assert os.path.getsize(p) == size and w.records_written == 0
    with pytest.raises(TypeError, match="header field 'x'"):
        F.FlightLogWriter(tmp_path / "h.cnlog", {"x": object()})
    assert not (tmp_path / "h.cnlog").exists()
    with pytest.raises(ValueError, match="closed"):
        w.write("predict", {})


def test_one_os_write_per_record_and_fsync_every(tmp_path, monkeypatch):
    writes, syncs = [], []
    real_write, real_fsync = os.write, os.fsync
    p = tmp_path / "io.cnlog"
    w = F.FlightLogWriter(p, {})
    monkeypatch.setattr(F.os, "write", lambda fd, b: writes.append(len(b)) or real_write(fd, b))
    monkeypatch.setattr(F.os, "fsync", lambda fd: syncs.append(fd) or real_fsync(fd))
    w.fsync_every = 3
    sizes = [w.write("predict", {"x": np.arange(k, dtype=np.float64)}) for k in range(7)]
    assert writes == sizes and len(syncs) == 2
    w.close()
    assert len(syncs) == 3  # close fsyncs
    monkeypatch.undo()
    assert F.read_flight_log(p).records[6].arrays["x"].shape == (6,)


def test_short_writes_are_completed(tmp_path, monkeypatch):
    real_write = os.write
    p = tmp_path / "short.cnlog"
    w = F.FlightLogWriter(p, {})
    monkeypatch.setattr(F.os, "write", lambda fd, b: real_write(fd, bytes(b)[:max(1, len(b) // 3)]))
    w.write("predict", {"x": np.arange(100.0)})
    monkeypatch.undo()
    w.close()
    assert same(F.read_flight_log(p).records[0].arrays["x"], np.arange(100.0))


def test_sixty_array_records_read_back_whole(tmp_path):
    """A runtime step's worth of records of ~60 arrays, 300 of them: each write returns its
    size, the sizes add up to the bytes written, and every record reads back whole and
    bit-exact, in order. (What one costs is measured by the onboard benchmark,
    ``flightlog_write_us_median`` of ``python -m circumnav_onboard.bench``: a time is no test.)"""
    rng = np.random.default_rng(11)
    shapes = [(), (2,), (4,), (4, 4), (7,), (7, 4), (7, 4, 4), (2, 2), (3,), (6,)]
    arrays = {f"field_{i}": rng.normal(size=shapes[i % len(shapes)]) for i in range(58)}
    arrays["visible"] = np.bool_(True)
    arrays["ids"] = np.arange(7, dtype=np.int32)
    n = 300
    want, sizes = [], []
    with F.FlightLogWriter(tmp_path / "sixty.cnlog", {}) as w:
        for k in range(n):
            a = {**arrays, "field_0": np.float64(k)}
            want.append(("predict", a, {"k": k}))
            sizes.append(w.write("predict", a, {"k": k}))
        assert w.records_written == n and w.bytes_written == sum(sizes)
    log = F.read_flight_log(tmp_path / "sixty.cnlog")
    assert (log.skipped_bytes, log.corrupt_records, log.truncated) == (0, 0, False)
    assert [r.seq for r in log.records] == list(range(n))
    records_equal(log.records, want)


def test_flightlog_does_not_import_circumnav_jax():
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import circumnav_onboard.flightlog; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('circumnav_jax', 'jax')); "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code, _ONBOARD], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
