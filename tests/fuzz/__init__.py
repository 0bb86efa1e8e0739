"""Fuzzing of everything that reads untrusted bytes: frames on the bus, profiles, puppet files,
recordings.

``python -m tests.fuzz --n 100000`` runs the long version (see :mod:`tests.fuzz.__main__`);
``tests/test_fuzz.py`` runs a short one in CI. The targets live in :mod:`tests.fuzz.targets`.
"""
