"""The simulator: truth, sensors and the scans that run every agent of every trial at once.

* ``scenario``: ``Scenario`` (static) and ``Params`` (arrays: noise, filter, trajectory), ``validate``;
* ``dynamics``, ``sensors``, ``visibility``: the quadrotors' motion, UWB/VIO noise, line of sight and field of view;
* ``two_quadrotor``: the two-quadrotor circle run of the relative-localization study;
* ``open_loop``: scripted quadrotors and target with stereo detections (the DKF study);
* ``closed_loop``: the cooperative circumnavigation loop (``ClosedLoopParams``,
  ``simulate_closed_loop``): truth and scan only, each agent's step from :mod:`circumnav_jax.agent`.
"""
