"""The paper's studies, each a subpackage with the same parts:

* ``setup`` (constants, configuration, scenario), ``per_trial`` (one trial), ``report``
  (figures and report.md), ``study`` (``run``: the trials, the summary, the outputs) and,
  where it sweeps, ``sweep`` (its sweep adapter); the trial and the report read the setup,
  never each other;
* ``relative_localization`` (Table I, Fig. 5-6), ``dkf_occlusion`` (Fig. 7),
  ``circumnavigation`` (Fig. 8), ``real_uwb`` (the filters on the MILUV ranges);
* ``sweep_bias``, ``sweep_dkf``, ``sweep_formation``: the sweep studies; ``registry``: the
  studies by name; ``output``: the shared figure and results.json helper.

``circumnav reproduce`` runs the four studies; ``from circumnav_jax.studies import circumnavigation``
gives a study's ``run``, ``StudyConfig``, ``trial`` and constants.
"""
