"""Runtime direct feature mapping: y_D = A x + b from a profile, one frame at a time.

Only the features the profile selected are computed (a compiled sparse evaluator). Rest-pose
tuning (paper section 5.1): given a new performer's rest pose, the offset b is re-solved so that
the performer's rest pose maps exactly to the creature's rest pose, b' = y_rest - A x_rest;
the slopes A stay as designed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from puppetry.features.pool import compile_from_spec
from puppetry.profile import Profile

FloatArray = NDArray[np.float64]


class DirectMapper:
    """Computes the direct pose of one skeleton frame."""

    def __init__(self, profile: Profile, rest_pose: FloatArray | None = None) -> None:
        self.features = compile_from_spec(profile.feature_spec)
        # A is sparse by construction but small (N x K, K ~ tens): a dense product is fastest.
        self.a = profile.a_dense()
        self.b = profile.b.copy()
        self.designed_b = profile.b.copy()
        self.rest_values = profile.dof_rest.copy()
        self.lower, self.upper = profile.dof_lower, profile.dof_upper
        if rest_pose is not None:
            self.tune_rest(rest_pose)

    def features_at_rest(self, rest_pose: FloatArray) -> FloatArray:
        """The selected features of a motionless rest pose (derivatives zero)."""
        self.features.reset()
        x = self.features.step(np.asarray(rest_pose, dtype=np.float64))
        self.features.reset()
        return x

    def tune_rest(self, rest_pose: FloatArray) -> None:
        """Re-solve b so that ``rest_pose`` maps to the creature's rest DOF values."""
        x = self.features_at_rest(rest_pose)
        self.b = self.rest_values - self.a @ x

    def reset(self) -> None:
        """Forget feature history (after a tracking loss)."""
        self.features.reset()

    def step(self, positions: FloatArray) -> FloatArray:
        """y_D for one frame of joint positions (15, 3)."""
        x = self.features.step(positions)
        y = self.a.dot(x)  # (ndarray.dot: less call overhead than @ at this size)
        y += self.b
        # A finite sum means every value is finite (Inf or NaN anywhere makes it Inf or NaN).
        if not math.isfinite(float(np.add.reduce(y))) and not np.all(np.isfinite(y)):
            # A feature blew up (e.g. a degenerate joint angle): never let NaN out.
            y = np.where(np.isfinite(y), y, self.rest_values)
        return y
