"""Software in the loop (``circumnav sitl``): the exported agents fly in a simulated world.

* ``config``: the world's configuration and its validation; ``world_models``: path, walker,
  visibility and stereo models; ``world``: the real-time world (truth, feeds, MAVLink vehicles);
* ``scoring``: metrics and figures of a run; ``orchestration``: export, start the world and
  the runtimes, inject the failure, score;
* ``test_vehicle``, ``vehicle_rules``, ``vehicle_dynamics``: a MAVLink test vehicle for fast
  tests, with PX4's offboard rules as measured on PX4 SITL;
* ``px4_sitl``: find, unpack and start real PX4 SITL (SIH) instances; ``px4_vehicle``: the
  world's view of one (its ground truth, mode and armed flag).
"""
