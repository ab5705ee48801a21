"""Control: what agent i computes from its estimates and its neighbours' phases, pure.

* ``params``: :class:`~circumnav_jax.control.params.ControlParams` (gains, radius, period, bounds);
* ``oscillator``: the coupled phase oscillator (eq:oscillator) and its gains G_l;
* ``formation``: the desired states and the saturated formation controller (eq:formationtrackingcontrol);
* ``yaw``: the yaw controller (eq:yawcontrol).

Import the functions from their modules, e.g. ``from circumnav_jax.control.formation import formation_control``.
"""
