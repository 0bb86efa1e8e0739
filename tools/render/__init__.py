"""Offline rendering and export of recorded takes.

- :mod:`tools.render.take`: a recording's poses, skeletons and classifier states as arrays;
  which creature they drive, with the DOF order checked;
- :mod:`tools.render.gl`: the moderngl/EGL offscreen renderer (creature beside performer);
- :mod:`tools.render.hud`: the heads-up display (Pillow);
- :mod:`tools.render.video`: ``puppet render`` (MP4 through imageio-ffmpeg, PNG frames);
- :mod:`tools.render.export`: ``puppet export`` (the take as a glTF animation).

GL code lives here, never under ``puppetry/``. moderngl, Pillow and imageio-ffmpeg are the
``render`` extra; the machine needs EGL with Mesa (Debian: libegl1 libegl-mesa0
libgl1-mesa-dri).
"""
