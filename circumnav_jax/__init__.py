"""circumnav-jax: cooperative circumnavigation of a moving target by quadrotors with onboard sensing.

The package is in subpackages by concept; each imports only those below it:

  numerics      small-matrix algebra, polynomial vector maths, cotangent barriers, random streams, angles
  estimation    Algorithm 1, the relative filters, RLS, the event-triggered DKF and its variants
  control       the coupled oscillator, the formation controller and the yaw controller
  agent         one quadrotor, unbatched, what flies: messages, predict/update phases, packing, export
  sim           scenario, dynamics, sensors, visibility and the open and closed loops (truth and scan)
  experiment    Monte-Carlo, metrics, the sweep engine and the tuner (each receives a study adapter)
  studies       the paper's studies: setup, trial, report and sweep adapter of each
  datasets      MILUV UWB recordings, PX4 ULog files
  reference     the NumPy oracles (loop-per-trial, from the paper's equations)
  bench, sitl   benchmarks; software in the loop (world, orchestration, a PX4-like test vehicle)
  cli           the ``circumnav`` command

Importing the package is cheap and changes no global JAX configuration: x64 is enabled by
the entry points (CLI, studies), never on import. See docs/layout.md.
"""

__version__ = "0.1.0"
