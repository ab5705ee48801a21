"""Estimation (paper Sec. IV): the filters, pure ``init``/``step`` functions over NamedTuple states.

* ``uwb_preprocessing``: Algorithm 1 (3-sigma gate and EWM of the raw UWB ranges), ``UwbParams``;
* ``relative_kf``: the relative-localization filters (classical, modified, bias-compensated KF;
  eq:relative_measurement_cov ... eq:correctKFM), ``RelFilterParams``, their inputs, state and info;
  ``relative_kf_equations``: their predict, Joseph update and bias compensation on scalar leaves;
* ``rls``: the RLS baseline; ``filter_registry``: the four by name (``make_filter``, ``run_filter``);
* ``event_triggered_dkf``: the event-triggered DKF (Algorithm 2) and its variants (CI-DKF, always-fuse, local KF);
  ``event_triggered_dkf_equations``: its predict and update on flat leaves;
* ``centralized_kf``: the centralized KF yardstick; ``network_estimation``: one step of every
  agent's relative filters and DKF on a network;
* ``stereo``: the camera model (pixel and depth to q_i0); ``detection_input``: detections from the onboard decoder.
"""
