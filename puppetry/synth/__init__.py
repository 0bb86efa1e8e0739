"""A synthetic performer for tests and the demo.

- :mod:`.body`: a parametric human (presets by size and build) and its kinematics, producing the
  15 NiTE joints from interpretable pose parameters;
- :mod:`.motion`: pose-parameter trajectories that mimic creature DOFs and cycles, free motion
  and idle standing;
- :mod:`.noise`: a Kinect-like sensor model (jitter, dropouts, tracking losses, limb swaps);
- :mod:`.takes`: :class:`~puppetry.performance.Performance` takes of the designer, naive users,
  free motion and rest.

All randomness comes from a ``numpy.random.Generator`` passed in.
"""

from puppetry.synth.body import PRESETS, Body, Pose, preset
from puppetry.synth.noise import NoiseConfig, apply_noise
from puppetry.synth.takes import (
    designer_cycle_takes,
    designer_takes,
    free_motion_take,
    naive_user_take,
    rest_take,
)

__all__ = [
    "PRESETS",
    "Body",
    "NoiseConfig",
    "Pose",
    "apply_noise",
    "designer_cycle_takes",
    "designer_takes",
    "free_motion_take",
    "naive_user_take",
    "preset",
    "rest_take",
]
