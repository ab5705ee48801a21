"""Detection message and its conversion to q_i0 (circumnav_jax.estimation.detection_input)."""

from __future__ import annotations

import json
import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from circumnav_jax.estimation import detection_input as di
from circumnav_jax.estimation.stereo import default_camera, relative_position_to_pixel

FAST = settings(max_examples=60, deadline=None)

finite = st.floats(allow_nan=False, allow_infinity=False)
detections = st.builds(
    di.Detection, u_px=finite, v_px=finite,
    depth_m=st.floats(min_value=1e-6, max_value=1e6, allow_nan=False), confidence=st.floats(0.0, 1.0),
    timestamp_s=finite, camera_id=st.integers(0, 255))


def raw_binary(t=1.0, u=400.0, v=250.0, depth=2.0, conf=0.9, cid=0, magic=di.MAGIC, version=di.VERSION):
    """A binary message packed directly (bypassing the encoder's validation), with a valid CRC."""
    body = struct.pack("<2sBBddddd", magic, version, cid, t, u, v, depth, conf)
    return body + struct.pack("<I", zlib.crc32(body))


# ---------------------------------------------------------------------------------------
# encodings

def test_binary_layout():
    det = di.Detection(412.5, 233.25, 2.75, 0.875, 12.5, 3)
    raw = di.encode_binary(det)
    assert len(raw) == di.BINARY_SIZE == 48
    assert raw[:2] == b"CD" and raw[2] == 1 and raw[3] == 3
    assert struct.unpack_from("<5d", raw, 4) == (12.5, 412.5, 233.25, 2.75, 0.875)
    assert struct.unpack_from("<I", raw, 44)[0] == zlib.crc32(raw[:44])
    assert raw == raw_binary(12.5, 412.5, 233.25, 2.75, 0.875, 3)


@FAST
@given(detections)
def test_binary_round_trip(det):
    stats = di.DecodeStats()
    assert di.decode_binary(di.encode_binary(det), stats) == det
    assert stats.ok == 1 and stats.rejected_total == 0


@FAST
@given(detections)
def test_json_round_trip(det):
    stats = di.DecodeStats()
    text = di.encode_json(det)
    assert di.decode_json(text, stats) == det
    assert di.decode_json(text.encode("utf-8"), stats) == det
    assert stats.ok == 2 and json.loads(text)["type"] == "detection"


@pytest.mark.parametrize("data, reason", [
    (b"", "truncated"), (b"C", "truncated"), (b"CD", "truncated"),
    (raw_binary()[:47], "truncated"), (raw_binary() + b"\x00", "bad_length"),
    (b"XY" + raw_binary()[2:], "bad_magic"), (raw_binary(version=2), "bad_version"),
    (raw_binary()[:20] + bytes([raw_binary()[20] ^ 1]) + raw_binary()[21:], "bad_crc"),
    (raw_binary(u=math.nan), "not_finite"), (raw_binary(t=math.inf), "not_finite"),
    (raw_binary(depth=math.nan), "not_finite"), (raw_binary(depth=0.0), "bad_depth"),
    (raw_binary(depth=-1.0), "bad_depth"), (raw_binary(conf=1.5), "bad_confidence"),
    (raw_binary(conf=-0.1), "bad_confidence"), (raw_binary(conf=math.nan), "not_finite"),
    ("CD", "bad_type"), (None, "bad_type"), (12, "bad_type"),
])
def test_binary_bad_input(data, reason):
    stats = di.DecodeStats()
    assert di.decode_binary(data, stats) is None
    assert stats.rejected == {reason: 1} and stats.ok == 0


GOOD_JSON = {"type": "detection", "version": 1, "camera_id": 0, "timestamp_s": 1.0, "u_px": 400.0,
             "v_px": 250.0, "depth_m": 2.0, "confidence": 0.9}


def _with(**kw):
    obj = dict(GOOD_JSON)
    for k, v in kw.items():
        if v is _DROP:
            obj.pop(k)
        else:
            obj[k] = v
    return json.dumps(obj)


_DROP = object()


@pytest.mark.parametrize("text, reason", [
    ("", "bad_json"), ("{", "bad_json"), ("[1, 2]", "bad_json"), ("null", "bad_json"),
    (b"\xff\xfe", "bad_json"), ("[" * 100_000, "bad_json"), (None, "bad_type"), (3.5, "bad_type"),
    (_with(type=_DROP), "missing_field"), (_with(depth_m=_DROP), "missing_field"),
    (_with(camera_id=_DROP), "missing_field"), (_with(type="box"), "bad_magic"),
    (_with(version=2), "bad_version"), (_with(version=True), "bad_version"),
    (_with(u_px="400"), "bad_field_type"), (_with(confidence=True), "bad_field_type"),
    (_with(u_px=None), "bad_field_type"), (_with(camera_id=1.0), "bad_camera_id"),
    (_with(camera_id=256), "bad_camera_id"), (_with(camera_id=-1), "bad_camera_id"),
    (_with(confidence=1.01), "bad_confidence"), (_with(depth_m=0), "bad_depth"),
    (_with(u_px=10 ** 400), "not_finite"),
    (json.dumps(GOOD_JSON).replace("400.0", "NaN"), "not_finite"),
    (json.dumps(GOOD_JSON).replace("400.0", "1e999"), "not_finite"),
    (json.dumps(GOOD_JSON).replace("0.9", "Infinity"), "not_finite"),
])
def test_json_bad_input(text, reason):
    stats = di.DecodeStats()
    assert di.decode_json(text, stats) is None
    assert stats.rejected == {reason: 1}


def test_json_ignores_unknown_fields_and_accepts_integers():
    det = di.decode_json(_with(u_px=400, class_name="person", bbox=[1, 2, 3, 4]))
    assert det == di.Detection(400.0, 250.0, 2.0, 0.9, 1.0, 0)


@FAST
@given(st.binary(max_size=100))
def test_decoders_never_raise_on_arbitrary_bytes(data):
    stats = di.DecodeStats()
    di.decode_binary(data, stats)
    di.decode_json(data, stats)
    assert stats.ok + stats.rejected_total == 2


@FAST
@given(st.text(max_size=100) | st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(),
                                             lambda c: st.lists(c) | st.dictionaries(st.text(), c), max_leaves=10)
       .map(lambda o: json.dumps(o)))
def test_json_decoder_never_raises_on_arbitrary_text(text):
    stats = di.DecodeStats()
    di.decode_json(text, stats)
    assert stats.ok + stats.rejected_total == 1


@pytest.mark.parametrize("det", [
    di.Detection(1.0, 2.0, math.nan, 0.5, 0.0), di.Detection(1.0, 2.0, 3.0, 1.5, 0.0),
    di.Detection(1.0, 2.0, 3.0, 0.5, 0.0, camera_id=300), di.Detection(1.0, 2.0, -3.0, 0.5, 0.0)])
def test_encoders_refuse_invalid_detections(det):
    with pytest.raises(ValueError):
        di.encode_binary(det)
    with pytest.raises(ValueError):
        di.encode_json(det)


# ---------------------------------------------------------------------------------------
# q_i0

def test_q_known_answer_straight_ahead():
    cam = default_camera()
    # target 3 m ahead of the body origin at the camera's height: the principal point,
    # depth 3 - 0.1 (the camera sits 0.1 m ahead); q_i0 = p_i - p_0 = -(target in local axes)
    det = di.Detection(424.0, 240.0, 2.9, 0.9, 10.0)
    np.testing.assert_allclose(di.detection_to_q_i0(det, 0.0, 10.0, cam), [-3.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(di.detection_to_q_i0(det, np.pi / 2, 10.0, cam), [0.0, -3.0], atol=1e-12)


@pytest.mark.parametrize("q_true, height, psi", [
    ((-2.0, 0.5), 0.0, 0.1), ((1.2, -3.1), -0.4, 1.9), ((0.3, 2.2), 0.25, -1.4), ((-4.0, -4.0), -1.0, 0.8)])
def test_q_from_a_projected_target_matches_the_geometry(q_true, height, psi):
    cam = default_camera()
    q_true = np.asarray(q_true, dtype=np.float64)
    # point the camera at the target (yaw towards p_0 - p_i plus an offset inside the field of view)
    rel = -q_true
    yaw = math.atan2(rel[1], rel[0]) + 0.3 * math.sin(psi)
    u, v, depth = (float(x) for x in relative_position_to_pixel(q_true, height, yaw, cam))
    assert depth > 0 and 0 <= u <= 848 and 0 <= v <= 480
    det = di.Detection(u, v, depth, 0.8, 100.0, 0)
    for decoded in (di.decode_binary(di.encode_binary(det)), di.decode_json(di.encode_json(det))):
        q = di.detection_to_q_i0(decoded, yaw, 100.05, cam)
        assert q.dtype == np.float64
        np.testing.assert_allclose(q, q_true, rtol=0, atol=1e-9)


def test_stale_low_confidence_and_missing_detections_are_not_visible():
    cam = default_camera()
    det = di.Detection(424.0, 240.0, 2.9, 0.6, 10.0)
    visible = lambda q: bool(np.all(np.isfinite(q)))  # noqa: E731
    assert visible(di.detection_to_q_i0(det, 0.0, 10.2, cam))
    assert not visible(di.detection_to_q_i0(det, 0.0, 10.21, cam))  # older than max_age_s
    assert visible(di.detection_to_q_i0(det, 0.0, 10.5, cam, max_age_s=0.5))
    assert not visible(di.detection_to_q_i0(det, 0.0, 9.9, cam))  # from the future
    assert not visible(di.detection_to_q_i0(det, 0.0, 10.0, cam, min_confidence=0.7))
    assert not visible(di.detection_to_q_i0(None, 0.0, 10.0, cam))
    assert not visible(di.detection_to_q_i0(det._replace(depth_m=math.nan), 0.0, 10.0, cam))
    assert not visible(di.detection_to_q_i0(det._replace(camera_id=1), 0.0, 10.0, {0: cam}))
    assert visible(di.detection_to_q_i0(det._replace(camera_id=1), 0.0, 10.0, {1: cam}))
    assert di.detection_to_q_i0(det, 0.0, 30.0, cam).shape == (2,)


def test_detections_to_q_rows_per_agent():
    det = di.Detection(424.0, 240.0, 2.9, 0.9, 10.0)
    q = di.detections_to_q([det, None, det._replace(confidence=0.1)], [0.0, 0.0, np.pi / 2], 10.0)
    assert q.shape == (3, 2)
    np.testing.assert_allclose(q[0], [-3.0, 0.0], atol=1e-12)
    assert np.all(np.isnan(q[1:]))
    with pytest.raises(ValueError):
        di.detections_to_q([det], [0.0, 1.0], 10.0)
