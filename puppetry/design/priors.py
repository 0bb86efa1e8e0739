"""Shipped None priors: real people not mimicking anything, for the motion classifier's None class.

``none_prior.npz`` (beside :mod:`puppetry.data`) holds idle standing of ReActIdle persons 000
and 002 (MIT, Copyright (c) 2025 RSAIT; the notice is ``none_prior.LICENSE.txt`` beside it),
imported through the BVH importer at 30 Hz as the 15 joints in the stack's convention (made by
``scripts/make_none_prior.py``). ReActIdle persons 003, 007 and 008 are kept out of it for the
false-trigger test on idle standing (``bench/bench_real_people.py``).
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

PRIOR_FILE = "none_prior.npz"


@lru_cache(maxsize=4)
def _load(fps: float) -> tuple[FloatArray, ...]:
    with resources.files("puppetry.data").joinpath(PRIOR_FILE).open("rb") as fh:
        data = np.load(fh, allow_pickle=False)
        src_fps = float(data["fps"])
        takes = [np.asarray(data[k], dtype=np.float64) for k in sorted(data.files) if k != "fps"]
    out = []
    for p in takes:
        if abs(src_fps - fps) > 1e-6:
            # Linear resampling in time to the classifier's rate.
            t_src = np.arange(p.shape[0]) / src_fps
            t_dst = np.arange(0.0, t_src[-1], 1.0 / fps)
            flat = p.reshape(p.shape[0], -1)
            p = np.stack([np.interp(t_dst, t_src, flat[:, k]) for k in range(flat.shape[1])], axis=1)
            p = p.reshape(-1, *takes[0].shape[1:])
        p.setflags(write=False)
        out.append(p)
    return tuple(out)


def none_prior(fps: float) -> list[FloatArray]:
    """The prior's takes (T, 15, 3) at ``fps`` (read-only arrays)."""
    return list(_load(float(fps)))
