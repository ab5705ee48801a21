"""One quadrotor, unbatched: what flies. Imports estimation and control, never the simulator.

* ``messages``: what an agent carries (``AgentState``), measures, sends (``Message``) and receives (``Inbox``);
* ``phases``: ``agent_predict`` (DKF prior, the message) and ``agent_update`` (filters, DKF
  update, liveness, oscillator, formation and yaw control), the same functions the simulator runs;
* ``topology``: neighbour and link index tables;
* ``packing``: the named flat leaves of the exported functions and their per-dtype vectors;
* ``functions``: ``agent_functions``, one agent's init/predict/update/detect as the runtime calls them;
* ``tuned_file``: the tuned-parameter file a drone team flies (load, check, apply);
* ``export``: ``export_agent`` serialises those functions (jax.export) for the onboard runtime.
"""
