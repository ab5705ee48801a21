"""circumnav_onboard: the runtime that flies on each quadrotor's companion computer.

It is a separate installable package (``circumnav-onboard``, see ``onboard/pyproject.toml``)
and at run time it never imports ``circumnav_jax`` (the simulation and study library): what
it needs is re-implemented or copied here so the airborne footprint stays small.

Modules (no import cycles; pymavlink only under px4, which runtime imports lazily, when a
vehicle is flown):
  runtime: the real-time loop (``python -m circumnav_onboard.runtime CONFIG.json``): two
    phases per 10 Hz period on absolute deadlines, the flight log; :class:`Runtime`, main.
  agent_core: one agent's loop logic without sockets (the predict and update phases, the failsafe decision).
  runtime_config: RuntimeConfig, FailsafeConfig and the test-fault hooks.
  bench, replay: step latency and loop jitter on this computer; re-running a flight log.
  artifacts: loads the functions of ``circumnav export`` (sha256 and x64 checks, compiled
    ahead of time, warmed up) and calls them on packed numpy vectors.
  px4 (pymavlink): the MAVLink 2 link to PX4, re-exporting px4_link (Px4Link, telemetry in
    ENU, setpoints), px4_handshake (the offboard handshake), px4_setpoint (type masks),
    px4_modes (custom modes, constants), px4_frames (ENU/NED) and mavlink_io (pymavlink in
    MAVLink 2, non-blocking reads).
  link: the neighbour link, a UDP exchange of each agent's per-step message with a compact
    binary encoding, optional HMAC-SHA256 authentication and liveness tracking.
  feed: the sensor-feed packets (UWB range samples, target detections) over UDP.
  detection: the detector's messages (binary or JSON over UDP).
  uwb_serial: this agent's LinkTrack on a serial port (ranges for the filters), re-exporting
    linktrack_parser (the stream parser) and linktrack_frames (NodeFrame2/3 encode/decode).
  udp: creating and binding the UDP sockets of link, feed and detection.
  flightlog: the append-only, crash-tolerant flight-log format, re-exporting
    flightlog_writer, flightlog_reader and flightlog_format.
"""

__version__ = "0.1.0"
