"""Fault campaign (`circumnav faults`): kills and resumes, torn flight logs, live-runtime faults."""
