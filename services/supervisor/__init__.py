"""The supervisor: reads a launch file, starts, watches, restarts and stops every service.

:mod:`services.supervisor.launch` parses and validates launch files (everything that can be
checked is checked before any process starts); :mod:`services.supervisor.supervisor` runs them.
"""
