"""NoopLoop LinkTrack UWB serial protocol: the range-carrying NodeFrame2 and NodeFrame3.

A LinkTrack module in a distributed-ranging (DR) mode streams, over its UART (921600 baud by
default), frames that carry its ranges to the other modules. This module turns those bytes
into the raw range input of the filters (the 200 Hz samples that Algorithm 1 of the paper,
Sec. III-B, :mod:`circumnav_jax.estimation.uwb_preprocessing`, consumes):

* :class:`LinkTrackParser`: an incremental, resynchronising parser: ``feed(bytes)`` returns
  the frames completed so far; never raises on any byte content; counts what it saw in a
  :class:`ParserStats`;
* :class:`NodeFrame2`, :class:`NodeFrame3`, :class:`NodeRecord`: the parsed frames;
* :func:`ranges_from_frames`: per (own id, node id) pair, a time stamp and the distance in m
  (NaN where a node did not report), the filters' raw range input;
* :func:`encode_frame`: builds valid frames (tests, software-in-the-loop);
* :func:`iter_frames` (any binary file-like stream) and :func:`read_serial_frames` (a serial
  port through pyserial) as generators.

Protocol (common to all NLink frames)
-------------------------------------
All multi-byte fields are little-endian and packed (no padding)::

    offset  size  field
    0       1     frame header, 0x55
    1       1     function mark (0x04: NodeFrame2, 0x05: NodeFrame3)
    2       2     frame length (uint16): the whole frame, header and checksum included
    ...           payload
    L-1     1     checksum: the sum of bytes 0 .. L-2, modulo 256

Scales (the ``MULTIPLY_*`` constants of the reference unpacker): a distance or position is a
signed 24-bit integer in mm (value / 1000 -> m); a velocity int24 / 10000 -> m/s; the
voltage uint16 / 1000 -> V; an angle int16 / 100 -> deg; eop (estimated position precision)
uint8 / 100 -> m; an RSSI uint8 / -2 -> dB (fp_rssi: first-path power, rx_rssi: received
power). Times are uint32 in ms: ``system_time`` is the network's synchronised clock,
``local_time`` the module's own. Roles (:class:`Role`): 0 node, 1 anchor, 2 tag, 3 console,
4 data-transmission master, 5 data-transmission slave, 6 monitor.

NodeFrame2 (function mark 0x04; fixed part 119 bytes, 13 bytes per node)::

    offset  type           field
    0       uint8          header 0x55
    1       uint8          function mark 0x04
    2       uint16         frame length = 119 + 13 n + 1
    4       uint8          role
    5       uint8          id
    6       uint32         system_time (ms)
    10      uint8[3]       eop_3d (m * 100)
    13      int24[3]       pos_3d (m * 1000)
    22      int24[3]       vel_3d (m/s * 10000)
    31      9 bytes        reserved
    40      float32[3]     imu_gyro_3d (as sent)
    52      float32[3]     imu_acc_3d (as sent)
    64      12 bytes       reserved
    76      int16[3]       angle_3d (deg * 100)
    82      float32[4]     quaternion (in the order sent)
    98      4 bytes        reserved
    102     uint32         local_time (ms)
    106     10 bytes       reserved
    116     uint16         voltage (V * 1000)
    118     uint8          valid_node_count n
    119     n x 13 bytes   nodes: role uint8, id uint8, dis int24 (m * 1000), fp_rssi uint8,
                           rx_rssi uint8 (dB * -2), system_time uint32 (ms), 2 bytes reserved
    119+13n uint8          checksum

NodeFrame3 (function mark 0x05; fixed part 21 bytes, 7 bytes per node)::

    offset  type           field
    0       uint8          header 0x55
    1       uint8          function mark 0x05
    2       uint16         frame length = 21 + 7 n + 1
    4       uint8          role
    5       uint8          id
    6       uint32         local_time (ms)
    10      uint32         system_time (ms)
    14      4 bytes        reserved
    18      uint16         voltage (V * 1000)
    20      uint8          valid_node_count n
    21      n x 7 bytes    nodes: role uint8, id uint8, dis int24 (m * 1000), fp_rssi uint8,
                           rx_rssi uint8 (dB * -2)
    21+7n   uint8          checksum

Source of these layouts: NoopLoop's reference parser ``nooploop-dev/nlink_parser`` on GitHub,
``src/utils/nlink_unpack/nlink_linktrack_nodeframe2.c`` and ``nlink_linktrack_nodeframe3.c``
(packed structs ``nlt_nodeframe2_raw_t``/``nlt_nodeframe2_node_raw_t`` with
``fixed_part_size = 119``, ``function_mark = 0x04``; ``nlt_nodeframe3_raw_t``/
``nlt_nodeframe3_node_raw_t`` with ``fixed_part_size = 21``, ``function_mark = 0x05``), with
``nlink_utils.c/.h`` for the int24 decoding, the checksum and the scales; the older
``nlink_linktrack_node_frame2.h`` of the same project has the same NodeFrame2 layout, and
PX4's NoopLoop LinkTrack driver header names 0x05 as NodeFrame3 too. Note: function mark
0x06 is NodeFrame4 in that source (a different, tag-grouped layout), not NodeFrame3.

Validation beyond the reference parser (which trusts ``valid_node_count``): a frame is
accepted only when its declared length is exactly ``fixed + n * node + 1`` for its own node
count n. This makes resynchronisation after garbage sound: a candidate must match the header,
a known function mark, a plausible length, the checksum and the count.

Only what is written here was implemented; no code was copied from the sources above.

The frame types and their encoding live in :mod:`.linktrack_frames`, the stream parser in
:mod:`.linktrack_parser`; both are re-exported here. This module holds the serial side:
the range extraction, the readers and :class:`SerialRangeSource`.
"""

from __future__ import annotations

import enum  # noqa: F401 - importable from here as before the split
import struct  # noqa: F401
import time
from dataclasses import dataclass, field  # noqa: F401
from typing import Any, Iterable, Iterator, NamedTuple, Sequence, Union  # noqa: F401

import numpy as np

from .linktrack_frames import (_ANGLE_SCALE, _DIS_SCALE, _EOP_SCALE, _F2_FIXED, _F2_NODE,  # noqa: F401
                               _F3_FIXED, _F3_NODE, _RSSI_SCALE, _SPECS, _VEL_SCALE, _VOLT_SCALE, HEADER,
                               NODE_FRAME2_MARK, NODE_FRAME3_MARK, Frame, NodeFrame2, NodeFrame3, NodeRecord,
                               Role, _content_problem, _decode_checked, _decode_nodes, _encode_node, _int24,
                               _int24_bytes, _length_problem, _quantise, _Spec, _spec_for, _uint, checksum,
                               decode_frame, encode_frame)
from .linktrack_parser import LinkTrackParser, ParserStats, _holds_candidate_start  # noqa: F401

__all__ = [
    "HEADER", "NODE_FRAME2_MARK", "NODE_FRAME3_MARK", "DEFAULT_BAUDRATE", "Role",
    "NodeRecord", "NodeFrame2", "NodeFrame3", "Frame", "ParserStats", "LinkTrackParser",
    "encode_frame", "decode_frame", "checksum", "ranges_from_frames", "RangeSamples",
    "iter_frames", "read_serial_frames", "SerialRangeSource",
]

DEFAULT_BAUDRATE = 921600


# ---------------------------------------------------------------------------------------
# frames -> the filters' raw range input

class RangeSamples(NamedTuple):
    """Raw ranges, one row per frame.

    Attributes
    ----------
    time_s : ndarray (T,)
        The frame's time stamp (its ``system_time_ms`` / 1000 by default).
    pairs : ndarray (P, 2) int
        The columns: (own id, node id), own id being the reporting module.
    distance_m : ndarray (T, P) float64
        Distance of each pair in that frame; NaN where the frame does not report the pair
        (another module's frame, or a node that did not answer): the "missing" value that
        :func:`circumnav_jax.estimation.uwb_preprocessing.sample_step` skips.
    """

    time_s: np.ndarray
    pairs: np.ndarray
    distance_m: np.ndarray


def ranges_from_frames(frames: Iterable[Frame], pairs: Sequence[tuple[int, int]] | None = None,
                       clock: str = "system") -> RangeSamples:
    """Turn parsed frames into the filters' raw range input.

    Parameters
    ----------
    frames : iterable of NodeFrame2 / NodeFrame3
        In arrival order (e.g. from :func:`iter_frames`); frames from several modules may be
        mixed.
    pairs : sequence of (own id, node id), optional
        The columns wanted, in order (e.g. the links of the filter). Default: every pair seen,
        sorted. Records of other pairs are ignored.
    clock : {"system", "local"}
        Time stamp source: the network-synchronised ``system_time`` (default) or the module's
        ``local_time``; ms -> s. The uint32 ms clocks wrap after about 49.7 days (not unwrapped).

    Returns
    -------
    RangeSamples
    """
    if clock not in ("system", "local"):
        raise ValueError(f"clock must be 'system' or 'local', not {clock!r}")
    frames = list(frames)
    if pairs is None:
        pairs = sorted({(f.id, node.id) for f in frames for node in f.nodes})
    pairs = [(int(a), int(b)) for a, b in pairs]
    column = {pair: k for k, pair in enumerate(pairs)}
    distance = np.full((len(frames), len(pairs)), np.nan)
    times = np.empty(len(frames))
    for t, f in enumerate(frames):
        times[t] = (f.system_time_ms if clock == "system" else f.local_time_ms) / 1000.0
        for node in f.nodes:
            k = column.get((f.id, node.id))
            if k is not None:
                distance[t, k] = node.distance_m
    return RangeSamples(times, np.asarray(pairs, dtype=np.int64).reshape(-1, 2), distance)


# ---------------------------------------------------------------------------------------
# readers

def iter_frames(stream: Any, parser: LinkTrackParser | None = None, chunk_size: int = 4096) -> Iterator[Frame]:
    """Frames from a binary file-like ``stream`` (anything with ``read(n)``) until its end.

    An empty read (or None, from a non-blocking stream with nothing ready) is taken as the
    end of the stream; the parser is then flushed. Pass your own ``parser`` to read its
    :attr:`~LinkTrackParser.stats` afterwards.
    """
    if parser is None:
        parser = LinkTrackParser()
    while True:
        chunk = stream.read(chunk_size)
        if not chunk:
            yield from parser.flush()
            return
        yield from parser.feed(chunk)


def read_serial_frames(port: Any, baudrate: int = DEFAULT_BAUDRATE, parser: LinkTrackParser | None = None,
                       timeout_s: float = 0.05, max_frames: int | None = None,
                       max_idle_s: float | None = None) -> Iterator[Frame]:
    """Frames from a LinkTrack on a serial port, as they arrive (a generator).

    Parameters
    ----------
    port : str or serial.Serial
        A device name (``"/dev/ttyUSB0"``, ``"COM3"``) or any pyserial URL (``"loop://"``,
        ``"socket://host:port"``, ``"rfc2217://..."``), opened with
        ``serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s)`` (for a device
        name that is ``serial.Serial(port, baudrate)``) and closed when the generator ends;
        or an already open port object (anything with ``read`` and ``in_waiting``), left open.
    baudrate : int
        921600 (the LinkTrack default) unless configured otherwise in NAssistant.
    parser : LinkTrackParser, optional
        Pass one to read its stats.
    timeout_s : float
        Read timeout of a port opened here: how long one read waits for the first byte.
    max_frames : int, optional
        Stop after this many frames.
    max_idle_s : float, optional
        Stop when no byte arrived for this long (default: run until closed).
    """
    if parser is None:
        parser = LinkTrackParser()
    own = not hasattr(port, "read")
    if own:
        import serial  # pyserial; imported here so the rest of the module works without it

        port = serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s)
    try:
        count, last_data = 0, time.monotonic()
        while True:
            chunk = port.read(max(1, port.in_waiting))
            now = time.monotonic()
            if chunk:
                last_data = now
                for frame in parser.feed(chunk):
                    yield frame
                    count += 1
                    if max_frames is not None and count >= max_frames:
                        return
            elif max_idle_s is not None and now - last_data >= max_idle_s:
                return
    finally:
        if own:
            port.close()


class SerialRangeSource:
    """The onboard runtime's UWB input: this agent's LinkTrack on a serial port, read without
    blocking inside the real-time loop (select on :meth:`fileno`, then :meth:`poll`).

    Parameters
    ----------
    port : str or port object
        A device name or pyserial URL (opened with ``timeout=0``: reads never block), or an
        already open port object with ``read``, ``in_waiting`` and ``fileno``.
    module_id : int
        This agent's own LinkTrack id: only the frames it reports are used (a module in DR
        mode may also relay others' frames).
    agents : mapping {node id: agent id}
        Which swarm agent each remote LinkTrack id belongs to; ranges to other ids are
        counted in ``unknown_node`` and dropped.
    """

    def __init__(self, port: Any, module_id: int, agents: dict, baudrate: int = DEFAULT_BAUDRATE):
        self.parser = LinkTrackParser()
        self.module_id = int(module_id)
        self.agents = {int(k): int(v) for k, v in agents.items()}
        self._own = not hasattr(port, "read")
        if self._own:
            import serial

            port = serial.serial_for_url(port, baudrate=baudrate, timeout=0)
        self.port = port
        self.counts = {"frames": 0, "other_module": 0, "unknown_node": 0, "ranges": 0}

    def fileno(self) -> int:
        return self.port.fileno()

    def poll(self) -> list[tuple[int, float]]:
        """(peer agent id, raw range in m) of every range received since the last poll."""
        out = []
        try:
            chunk = self.port.read(max(1, self.port.in_waiting))
        except (OSError, ValueError):  # a port that went away: no ranges (the runtime's UWB timeout acts)
            return out
        for frame in self.parser.feed(chunk or b""):
            self.counts["frames"] += 1
            if frame.id != self.module_id:
                self.counts["other_module"] += 1
                continue
            for node in frame.nodes:
                peer = self.agents.get(node.id)
                if peer is None:
                    self.counts["unknown_node"] += 1
                    continue
                out.append((peer, float(node.distance_m)))
                self.counts["ranges"] += 1
        return out

    def close(self) -> None:
        if self._own:
            self.port.close()
