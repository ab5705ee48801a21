"""Fault campaign (`circumnav faults`): kills and resumes, torn flight logs, live-runtime faults.

Modules: :mod:`.campaign` (the driver: every section, the summary, the invariants) and
:mod:`.report` (its report.md); the sections :mod:`.packets` (the neighbour link of a flying
runtime under bad packets at a high rate), :mod:`.mavlink_faults` (the MAVLink reader fed
garbage and well-formed wrong messages), :mod:`.full_disk` (the flight log's disk full while
the loop flies), :mod:`.kill_resume` and :mod:`.torn_logs`; their private helpers
:mod:`._flight` (a live flight of onboard runtimes and the SITL world, with a relay and taps
on the neighbour link) and :mod:`._attacker` (the bad packets).
"""
