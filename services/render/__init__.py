"""Offline rendering and export of recorded takes.

- :mod:`services.render.take`: a recording's poses, skeletons and classifier states as arrays;
  which creature they drive, with the DOF order checked;
- :mod:`services.render.gl`: the moderngl/EGL offscreen renderer (creature beside performer);
- :mod:`services.render.hud`: the heads-up display (Pillow);
- :mod:`services.render.video`: ``puppet render`` (MP4 through imageio-ffmpeg, PNG frames);
- :mod:`services.render.export`: ``puppet export`` (the take as a glTF animation).

GL code lives here, never under ``puppetry/``. moderngl, Pillow and imageio-ffmpeg are the
``render`` extra; the machine needs EGL with Mesa (Debian: libegl1 libegl-mesa0
libgl1-mesa-dri).
"""
