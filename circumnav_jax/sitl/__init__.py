"""Software in the loop (``circumnav sitl``): the exported agents fly in a simulated world.

* ``config``: the world's configuration and its validation; ``world_models``: path, walker,
  visibility and stereo models; ``world``: the real-time world (truth, feeds, MAVLink vehicles);
* ``scoring``: metrics and figures of a run; ``orchestration``: export, start the world and
  the runtimes, inject the failure, score;
* ``test_vehicle``, ``vehicle_dynamics``: a PX4-like MAVLink test vehicle for fast tests.
"""
