"""circumnav_onboard: the runtime that flies on each quadrotor's companion computer.

It is a separate installable package (``circumnav-onboard``, see ``onboard/pyproject.toml``)
and at run time it never imports ``circumnav_jax`` (the simulation and study library): what
it needs is re-implemented or copied here so the airborne footprint stays small.

Modules:
  artifacts: loads the functions of ``circumnav export`` (sha256 and x64 checks, compiled
    ahead of time, warmed up) and calls them on packed numpy vectors.
  runtime: the real-time loop (``python -m circumnav_onboard.runtime CONFIG.json``): two
    phases per 10 Hz period on absolute deadlines, failsafes, the flight log.
  px4: the MAVLink 2 link to PX4 (telemetry in ENU, setpoints, the offboard handshake).
  link: the neighbour link, a UDP exchange of each agent's per-step message with a compact
    binary encoding, optional HMAC-SHA256 authentication and liveness tracking.
  feed: the sensor-feed packets (UWB range samples, target detections) over UDP.
  flightlog: the append-only, crash-tolerant flight-log format.
  replay: re-running a flight log through the same (or other) exported functions.
  bench: step latency and loop jitter on this computer.
  test_vehicle: a PX4-like test vehicle on loopback UDP (a test fixture and demo; not PX4).
"""

__version__ = "0.1.0"
