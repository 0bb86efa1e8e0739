"""Replay: publishes a recording in place of capture."""
