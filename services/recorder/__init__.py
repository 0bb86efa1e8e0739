"""Recorder: subscribes to every recorded topic and writes one recording file."""
