"""The identity of a DOF list: which vector layout a pose frame's values follow.

A :class:`protocol.frames.CreaturePose` carries ``dof_set``; every reader of poses (servo,
stage, render, the design recorder) compares it with the DOF list it expects and refuses what
does not match. One rule, here, for every writer and reader (the profile's
:attr:`puppetry.profile.Profile.dof_set`, a built-in creature without a profile, a recorded take).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence


def dof_set_id(creature: str, dof_names: Sequence[str]) -> str:
    """``<creature>-<first 8 hex digits of the SHA-256 of the DOF names, one per line>``.

    The same DOF names in the same order give the same id; a renamed, added, dropped or
    reordered DOF gives another (``dof_set_id("mammoth", ...)`` is ``"mammoth-eed7853a"`` for
    the built-in mammoth's 20 DOFs).
    """
    h = hashlib.sha256("\n".join(dof_names).encode()).hexdigest()[:8]
    return f"{creature}-{h}"


__all__ = ["dof_set_id"]
