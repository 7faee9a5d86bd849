"""Motive's frame to the world frame (right-handed, z up, metres).

Motive streams Y-up by default (x, y up, z: right-handed). The world frame
of this project is right-handed and z up. The bridge maps Motive's axes to
the world's by a +90 degree rotation about x, written R:

    world x =  motive x
    world y = -motive z
    world z =  motive y

R = [[1, 0, 0], [0, 0, -1], [0, 1, 0]], det R = +1 (a proper rotation, so
handedness is kept).

A rigid body made in Motive takes Motive's axes as its own (its local y is
up when it was created level), so its orientation is re-expressed on both
sides: R_world = R · R_motive · Rᵀ. In quaternions that is q' = r ⊗ q ⊗ r⁻¹
with r the rotation R, which leaves qw unchanged and maps the vector part
(qx, qy, qz) by R: (qx, -qz, qy). A body level and facing Motive's +x is
then the identity in the world, and a yaw of θ about Motive's y (counter-
clockwise seen from above) is a yaw of θ about the world's z.

With Motive set to stream Z-up the data is already in the world frame and
passes unchanged. The maps are exact (permutations and sign flips), so
`world_to_yup(*yup_to_world(p, q)) == (p, q)` bit for bit.
"""

from __future__ import annotations


def yup_to_world(position, quaternion):
    """Motive Y-up (position xyz, quaternion xyzw) -> world Z-up."""
    x, y, z = position
    qx, qy, qz, qw = quaternion
    return (x, -z, y), (qx, -qz, qy, qw)


def world_to_yup(position, quaternion):
    """World Z-up -> Motive Y-up (the inverse of :func:`yup_to_world`)."""
    x, y, z = position
    qx, qy, qz, qw = quaternion
    return (x, z, -y), (qx, qz, -qy, qw)


def to_world(position, quaternion, up_axis: str):
    if up_axis == "y":
        return yup_to_world(position, quaternion)
    if up_axis == "z":
        return tuple(position), tuple(quaternion)
    raise ValueError(f"up axis must be 'y' or 'z', not {up_axis!r}")


def from_world(position, quaternion, up_axis: str):
    if up_axis == "y":
        return world_to_yup(position, quaternion)
    if up_axis == "z":
        return tuple(position), tuple(quaternion)
    raise ValueError(f"up axis must be 'y' or 'z', not {up_axis!r}")
