"""Target detections from an onboard detector and depth camera, as input to the filters.

A detector such as YOLOv5 on the colour image gives the target's bounding box; its centre
pixel (U, V) and the aligned depth image's depth D at that pixel are the measurement of the
paper's Sec. III-B (eq:target_relative_pos). The message that carries one detection from the
detector process to the estimator, its two encodings, their decoders and the freshness gate
are in :mod:`circumnav_onboard.detection` (the onboard runtime receives them itself) and are
re-exported here; this module adds their conversion to q_i0 = p_i - p_0 with the library's
camera model (:mod:`circumnav_jax.estimation.stereo`).

Visibility: :func:`detection_to_q_i0` returns NaN (the closed loop's "not visible", see
:class:`circumnav_jax.sim.closed_loop.OwnMeasurements`) for a missing, invalid, stale (older than
``max_age_s``, or from the future beyond ``max_future_s``) or low-confidence (below
``min_confidence``) detection.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from circumnav_onboard.detection import (BINARY_SIZE, MAGIC, VERSION, DecodeStats, Detection, decode_binary,
                                         decode_json, encode_binary, encode_json, is_fresh, validate_detection)

from circumnav_jax.estimation.stereo import CameraParams, default_camera, pixel_to_relative_position

__all__ = ["MAGIC", "VERSION", "BINARY_SIZE", "Detection", "DecodeStats", "validate_detection",
           "encode_binary", "decode_binary", "encode_json", "decode_json", "is_fresh",
           "detection_to_q_i0", "detections_to_q"]


def _camera_for(det: Detection, cam: CameraParams | Mapping[int, CameraParams] | None) -> CameraParams | None:
    if cam is None:
        return default_camera()
    if isinstance(cam, CameraParams):
        return cam
    return cam.get(int(det.camera_id))


def detection_to_q_i0(det: Detection | None, psi: float, now_s: float,
                      cam: CameraParams | Mapping[int, CameraParams] | None = None, max_age_s: float = 0.2,
                      min_confidence: float = 0.5, max_future_s: float = 0.02) -> np.ndarray:
    """q_i0 = p_i - p_0 (2,), planar x-y in the local (world, ENU-aligned) frame, from a detection.

    The back-projection is :func:`circumnav_jax.estimation.stereo.pixel_to_relative_position`
    (X_B = R_C K^-1 [U, V, 1]' D + T_C, X_L = Rz(psi) X_B, q_i0 = -[X_L, Y_L];
    eq:target_relative_pos).

    Parameters
    ----------
    det : Detection or None
        None: no detection this period.
    psi : float
        The quadrotor's yaw (rad, counter-clockwise from x) at the detection's capture time.
    now_s : float
        The estimator's current time (same clock as ``timestamp_s``).
    cam : CameraParams or mapping camera_id -> CameraParams, optional
        The camera model; default :func:`circumnav_jax.estimation.stereo.default_camera`. With a mapping,
        a detection from an unknown camera is not visible.
    max_age_s, min_confidence, max_future_s : float
        The gate of :func:`is_fresh`.

    Returns
    -------
    ndarray (2,) float64
        q_i0, or [NaN, NaN] when the target does not count as visible. The arithmetic is done
        by JAX: float64 needs ``jax_enable_x64`` (as the library's entry points set it),
        otherwise the result carries float32 precision.
    """
    if not is_fresh(det, now_s, max_age_s, min_confidence, max_future_s):
        return np.full(2, np.nan)
    camera = _camera_for(det, cam)
    if camera is None:
        return np.full(2, np.nan)
    q = pixel_to_relative_position(np.float64(det.u_px), np.float64(det.v_px), np.float64(det.depth_m),
                                   np.float64(psi), camera)
    return np.asarray(q, dtype=np.float64)


def detections_to_q(dets: Sequence[Detection | None], psi: Sequence[float], now_s: float,
                    cam: CameraParams | Mapping[int, CameraParams] | None = None, **gate: float) -> np.ndarray:
    """:func:`detection_to_q_i0` for N agents: (N, 2), NaN rows where not visible (the layout
    of the closed loop's stereo q, one row per agent). ``gate``: ``max_age_s``,
    ``min_confidence``, ``max_future_s``."""
    psi = np.asarray(psi, dtype=np.float64).reshape(-1)
    if len(dets) != psi.shape[0]:
        raise ValueError(f"{len(dets)} detections but {psi.shape[0]} yaw angles")
    return np.stack([detection_to_q_i0(d, p, now_s, cam, **gate) for d, p in zip(dets, psi)]).reshape(-1, 2)
