"""A fake Dynamixel Protocol 2.0 bus: X-series servos emulated behind a pty, for tests and users
without hardware. Start it with ``python -m hw.fakebus`` / ``puppet fakebus`` or, from Python,
:func:`hw.fakebus.launcher.running_fakebus`.
"""
