"""Creature rigs: skeleton, skinned mesh, active DOFs, clips; forward kinematics and skinning."""

from puppetry.rig.model import Clip, Creature, Dof, Mesh, Rig, VertexGroup

__all__ = ["Clip", "Creature", "Dof", "Mesh", "Rig", "VertexGroup"]
