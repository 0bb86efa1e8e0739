"""Offline tools: not services, nothing registers or launches them (openpilot's ``tools/``).

- :mod:`tools.render`: ``puppet render`` and ``puppet export`` (a recorded take as video or glTF);
- :mod:`tools.viz`: headless matplotlib figures (creature contact sheets, the design report).

The top layer: a tool may import ``services`` (and everything below); nothing below imports
``tools`` (``tests/test_layers.py``).
"""
