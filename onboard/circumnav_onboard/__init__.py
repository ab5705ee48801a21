"""circumnav_onboard: the runtime that flies on each quadrotor's companion computer.

It is a separate installable package (``circumnav-onboard``, see ``onboard/pyproject.toml``)
and at run time it never imports ``circumnav_jax`` (the simulation and study library): what
it needs is re-implemented or copied here so the airborne footprint stays small.

Modules:
  link: the neighbour link, a UDP exchange of each agent's per-step message (phase, control,
    VIO displacement, stereo measurement, DKF prior, relative-filter estimates) with a
    compact binary encoding, optional HMAC-SHA256 authentication and liveness tracking.
"""

__version__ = "0.1.0"
