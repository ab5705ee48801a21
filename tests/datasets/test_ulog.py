"""Tests of the PX4 ULog importer (circumnav_jax/datasets/ulog.py) on a generated fixture.

tests/data/circle.ulg is written by tests/data/make_ulog_fixture.py (an independent minimal
ULog writer): a known circle, so the loader's NED and ENU outputs are checked against the
truth, not against pyulog.
"""

import importlib.util
import pathlib
import re

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

pytest.importorskip("pyulog")

from circumnav_jax.datasets import ulog as U  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parent.parent / "data"
FIXTURE = DATA / "circle.ulg"

_spec = importlib.util.spec_from_file_location("make_ulog_fixture", DATA / "make_ulog_fixture.py")
fx = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fx)

F32 = np.float32


def f32(a):
    """What the log stores: float32, read back as float64."""
    return np.asarray(a, dtype=np.float64).astype(F32).astype(np.float64)


@pytest.fixture(scope="module")
def track():
    return U.load_ulog(FIXTURE)


def truth_times():
    ts = fx.times_us(fx.LPOS_T0_US, fx.LPOS_DT_US, fx.LPOS_N)
    ta = fx.times_us(fx.ATT_T0_US, fx.ATT_DT_US, fx.ATT_N)
    return ts, (ts - fx.START_US) / 1e6, ta, (ta - fx.START_US) / 1e6


def test_fixture_is_up_to_date_and_small():
    data = FIXTURE.read_bytes()
    assert data == fx.build_log(), "regenerate: python tests/data/make_ulog_fixture.py"
    assert len(data) < 100_000 and data[:7] == b"ULog\x01\x12\x35"


def test_ned_exact(track):
    ts, t, _, _ = truth_times()
    tr = fx.trajectory(t)
    assert track.start_us == fx.START_US and track.instance == 0
    assert track.timestamp_us.dtype == np.uint64 and np.array_equal(track.timestamp_us, ts.astype(np.uint64))
    assert np.array_equal(track.t, t)  # seconds from the log start
    np.testing.assert_allclose(track.t[:3], [0.2, 0.24, 0.28], rtol=0, atol=1e-12)
    assert np.array_equal(track.pos_ned, f32(tr["pos"]))
    assert np.array_equal(track.vel_ned, f32(tr["vel"]))
    assert np.array_equal(track.heading_ned, f32(tr["heading"]))
    assert track.xy_valid.dtype == bool and track.xy_valid.all()
    assert np.array_equal(track.v_z_valid, np.arange(fx.LPOS_N) % 50 != 7)
    assert track.dropped == {"vehicle_local_position": 0, "vehicle_attitude": 0}
    assert not track.file_corrupt and track.warnings == ()


def test_enu_exact(track):
    _, t, _, _ = truth_times()
    p = f32(fx.trajectory(t)["pos"])
    v = f32(fx.trajectory(t)["vel"])
    assert np.array_equal(track.pos_enu, np.stack([p[:, 1], p[:, 0], -p[:, 2]], -1))
    assert np.array_equal(track.vel_enu, np.stack([v[:, 1], v[:, 0], -v[:, 2]], -1))
    assert np.all(track.pos_enu[:, 2] == F32(1.5))  # 1.5 m up
    assert np.array_equal(track.heading_enu, U.wrap_angle(np.pi / 2 - track.heading_ned))


def test_yaw_conventions():
    # NED yaw (0 = north, +pi/2 = east) -> ENU yaw (counter-clockwise from east)
    ned = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 4])
    np.testing.assert_allclose(U.wrap_angle(np.pi / 2 - ned), [np.pi / 2, 0.0, -np.pi / 2, np.pi, np.pi / 4],
                               atol=1e-15)
    w = U.wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.0, 7.0, -7.0]))
    assert np.all((w > -np.pi) & (w <= np.pi)) and w[0] == np.pi and w[1] == np.pi
    # a pure-yaw PX4 quaternion (FRD -> NED, w x y z) facing east
    q = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    assert U.quat_yaw(q) == pytest.approx(np.pi / 2)
    assert U.quat_yaw(U.ned_frd_to_enu_flu(q)) == pytest.approx(0.0, abs=1e-15)


def test_heading_points_at_the_circle_centre_in_enu(track):
    """Independent check of the ENU yaw: the vehicle faces the centre, so its ENU yaw is the
    ENU bearing of the centre (east, north) = (-0.5, 1.0) from its ENU position."""
    ce, cn = fx.CENTER_NE[1], fx.CENTER_NE[0]
    bearing = np.arctan2(cn - track.pos_enu[:, 1], ce - track.pos_enu[:, 0])
    np.testing.assert_allclose(U.wrap_angle(track.heading_enu - bearing), 0.0, atol=1e-6)
    # the attitude's yaw, through the quaternion, agrees
    _, _, ta, t_att = truth_times()
    tr = fx.trajectory(t_att)
    assert np.array_equal(track.t_att, t_att) and np.array_equal(track.timestamp_att_us, ta.astype(np.uint64))
    assert np.array_equal(track.q_ned, f32(tr["q"]))  # q[0] is w
    np.testing.assert_allclose(U.wrap_angle(track.yaw_ned - tr["heading"]), 0.0, atol=1e-6)
    np.testing.assert_allclose(track.yaw_enu, U.wrap_angle(np.pi / 2 - track.yaw_ned), atol=0)
    pe = np.stack([fx.CENTER_NE[1] + fx.RADIUS * np.sin(fx.OMEGA * t_att),
                   fx.CENTER_NE[0] + fx.RADIUS * np.cos(fx.OMEGA * t_att)], -1)
    np.testing.assert_allclose(U.wrap_angle(track.yaw_enu - np.arctan2(cn - pe[:, 1], ce - pe[:, 0])), 0.0,
                               atol=1e-6)


def _rot(q):
    """Rotation matrix of quaternion(s) [w, x, y, z] (normalised first: the logged ones are float32)."""
    q = np.asarray(q) / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def test_enu_quaternion_is_the_frame_change(track):
    T = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # NED -> ENU
    B = np.diag([1.0, -1, -1])  # FLU -> FRD
    np.testing.assert_allclose(_rot(track.q_enu), T @ _rot(track.q_ned) @ B, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(track.q_enu, axis=-1), np.linalg.norm(track.q_ned, axis=-1),
                               atol=1e-12)
    np.testing.assert_allclose(U.wrap_angle(U.quat_yaw(track.q_enu) - track.yaw_enu), 0.0, atol=1e-12)
    # body forward in ENU points (horizontally) at the circle centre; body left (FLU y) is +90 deg of it
    fwd = _rot(track.q_enu)[:, :, 0]
    left = _rot(track.q_enu)[:, :, 1]
    np.testing.assert_allclose(U.wrap_angle(np.arctan2(fwd[:, 1], fwd[:, 0]) - track.yaw_enu), 0, atol=1e-9)
    np.testing.assert_allclose(U.wrap_angle(np.arctan2(left[:, 1], left[:, 0]) - track.yaw_enu - np.pi / 2), 0,
                               atol=0.01)  # up to the small roll and pitch


def test_instance_zero_not_the_decoy(track):
    assert np.all(track.pos_ned[:, 0] < 10)  # the decoy (instance 1, subscribed first) is 100 m north
    decoy = U.load_ulog(FIXTURE, instance=1, attitude_instance=0)
    assert decoy.instance == 1 and decoy.t.size == fx.DECOY_N and np.all(decoy.pos_ned[:, 0] > 90)
    with pytest.raises(U.UlogDataError, match=r"circle.ulg: topic 'vehicle_attitude' has no instance 1 "
                                              r"\(instances: \[0\]\)"):
        U.load_ulog(FIXTURE, instance=1)
    with pytest.raises(U.UlogDataError, match=r"no instance 2 \(instances: \[0, 1\]\)"):
        U.load_ulog(FIXTURE, instance=2, attitude_instance=0)


def test_displacements_match_the_circle(track):
    d = U.displacements(track, dt=0.1)
    k = np.arange(d.t.size)
    np.testing.assert_allclose(d.t, 0.2 + 0.1 * k, atol=1e-12)
    assert d.t[-1] <= track.t[-1] < d.t[-1] + 0.1 and d.t.size == 100
    assert d.pos_enu.shape == (100, 3) and d.delta_enu.shape == (99, 3) and d.yaw_enu.shape == (100,)
    tr = fx.trajectory(d.t)
    p_enu = np.stack([tr["pos"][:, 1], tr["pos"][:, 0], -tr["pos"][:, 2]], -1)
    # linear interpolation of a 25 Hz circle: chord error R w^2 h^2 / 8 = 2.5e-4 m
    np.testing.assert_allclose(d.pos_enu, p_enu, atol=4e-4)
    np.testing.assert_allclose(d.pos_enu[::2], p_enu[::2], atol=1e-6)  # grid points on samples (every 0.2 s)
    np.testing.assert_allclose(d.delta_enu, np.diff(p_enu, axis=0), atol=8e-4)
    assert np.array_equal(d.delta_enu, np.diff(d.pos_enu, axis=0)) and np.all(d.delta_enu[:, 2] == 0)
    np.testing.assert_allclose(np.linalg.norm(d.delta_enu[:, :2], axis=1), 2 * 2.0 * np.sin(fx.OMEGA * 0.1 / 2),
                               atol=8e-4)  # the chord of 0.1 s of the circle
    # yaw from the 50 Hz attitude (from 0.21 s: NaN at 0.2 s); across the +-pi wrap too
    assert np.isnan(d.yaw_enu[0]) and np.isfinite(d.yaw_enu[1:]).all()
    want = U.wrap_angle(np.pi / 2 - tr["heading"])
    np.testing.assert_allclose(U.wrap_angle(d.yaw_enu[1:] - want[1:]), 0.0, atol=1e-5)
    assert np.ptp(np.unwrap(want)) > 2 * np.pi  # the yaw went round more than once
    h = U.displacements(track, dt=0.1, yaw_source="heading")
    np.testing.assert_allclose(U.wrap_angle(h.yaw_enu - want), 0.0, atol=1e-5)
    assert d.max_gap_s == pytest.approx(0.04)


def test_displacements_options_and_errors(track):
    d = U.displacements(track, dt=0.25, t0=1.0)
    np.testing.assert_allclose(d.t[:3], [1.0, 1.25, 1.5], atol=1e-12)
    assert d.t[-1] <= track.t[-1] and d.delta_enu.shape == (d.t.size - 1, 3)
    with pytest.raises(ValueError, match="dt must be > 0"):
        U.displacements(track, dt=0)
    with pytest.raises(ValueError, match="yaw_source"):
        U.displacements(track, yaw_source="compass")
    with pytest.raises(ValueError, match="outside the position samples"):
        U.displacements(track, t0=100.0)


def test_missing_file_and_not_a_ulog(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ulg: no such ULog file"):
        U.load_ulog(tmp_path / "nope.ulg")
    p = tmp_path / "text.ulg"
    p.write_text("this is not a ULog file at all\n")
    with pytest.raises(U.UlogDataError, match="text.ulg: not a ULog file"):
        U.load_ulog(p)
    p.write_bytes(b"ULog")
    with pytest.raises(U.UlogDataError, match="text.ulg: not a ULog file"):
        U.load_ulog(p)


@pytest.mark.parametrize("kwargs, topic", [({"attitude": False}, "vehicle_attitude"),
                                           ({"local_position": False}, "vehicle_local_position")])
def test_log_without_a_topic(tmp_path, kwargs, topic):
    p = tmp_path / "partial.ulg"
    p.write_bytes(fx.build_log(**kwargs))
    with pytest.raises(U.UlogDataError, match=f"partial.ulg: no '{topic}' data in the log"):
        U.load_ulog(p)


@pytest.mark.parametrize("topic, field, shown", [("vehicle_local_position", "heading", "heading"),
                                                 ("vehicle_local_position", "z", "z"),
                                                 ("vehicle_attitude", "q", "q[0]")])
def test_log_without_a_field(tmp_path, topic, field, shown):
    p = tmp_path / "nofield.ulg"
    p.write_bytes(fx.build_log(drop_field=(topic, field)))
    with pytest.raises(U.UlogDataError, match=re.escape(f"nofield.ulg: topic '{topic}' has no field '{shown}'")):
        U.load_ulog(p)


def test_zero_and_repeated_timestamps_are_dropped(tmp_path):
    w = fx.ULogWriter(1_000_000)
    w.format("vehicle_local_position", fx.LPOS_FIELDS)
    w.format("vehicle_attitude", fx.ATT_FIELDS)
    lid = w.add_logged("vehicle_local_position", 0)
    aid = w.add_logged("vehicle_attitude", 0)
    stamps = [0, 2_000_000, 2_000_000, 2_500_000, 2_250_000, 3_000_000]
    for k, t in enumerate(stamps):
        w.data(lid, fx.pack(fx.LPOS_FIELDS, {"timestamp": t, "x": float(k), "heading": 0.5}))
    for t in (2_000_000, 3_000_000):
        w.data(aid, fx.pack(fx.ATT_FIELDS, {"timestamp": t, "q": [1.0, 0.0, 0.0, 0.0]}))
    p = tmp_path / "dup.ulg"
    p.write_bytes(bytes(w.buf))
    tr = U.load_ulog(p)
    assert tr.dropped == {"vehicle_local_position": 3, "vehicle_attitude": 0}
    assert np.array_equal(tr.t, [1.0, 1.5, 2.0]) and np.array_equal(tr.pos_ned[:, 0], [1.0, 3.0, 5.0])
    assert np.array_equal(tr.pos_enu[:, 1], [1.0, 3.0, 5.0])
    assert np.allclose(tr.yaw_enu, np.pi / 2)  # identity attitude: facing north
    w2 = fx.ULogWriter(0)
    w2.format("vehicle_local_position", fx.LPOS_FIELDS)
    w2.format("vehicle_attitude", fx.ATT_FIELDS)
    lid = w2.add_logged("vehicle_local_position", 0)
    aid = w2.add_logged("vehicle_attitude", 0)
    w2.data(lid, fx.pack(fx.LPOS_FIELDS, {"timestamp": 5}))
    w2.data(aid, fx.pack(fx.ATT_FIELDS, {"timestamp": 5}))
    p.write_bytes(bytes(w2.buf))
    with pytest.raises(U.UlogDataError, match="dup.ulg: topic 'vehicle_local_position' has 1 usable sample"):
        U.load_ulog(p)


def test_truncated_log_loads_what_is_there(tmp_path):
    data = FIXTURE.read_bytes()
    p = tmp_path / "cut.ulg"
    p.write_bytes(data[:len(data) // 2 + 7])
    tr = U.load_ulog(p)
    n = tr.t.size
    assert 10 < n < fx.LPOS_N
    _, t, _, _ = truth_times()
    assert np.array_equal(tr.pos_ned, f32(fx.trajectory(t[:n])["pos"]))


@settings(max_examples=60, deadline=None)
@given(cut=st.integers(16, 3000), junk=st.binary(max_size=400), flips=st.lists(st.integers(16, 3000), max_size=4))
def test_damaged_logs_give_a_track_or_a_clear_error(tmp_path_factory, cut, junk, flips):
    data = bytearray(FIXTURE.read_bytes()[:cut] + junk + FIXTURE.read_bytes()[cut:cut + 4000])
    for f in flips:
        data[f % len(data)] ^= 0x5A
    p = tmp_path_factory.getbasetemp() / "damaged.ulg"
    p.write_bytes(bytes(data))
    try:
        tr = U.load_ulog(p)
    except U.UlogDataError as e:
        assert "damaged.ulg" in str(e)
    else:
        assert tr.t.size >= 2 and np.all(np.diff(tr.t) > 0)
