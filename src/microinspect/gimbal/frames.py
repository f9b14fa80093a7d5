"""Gimbal attitude frame conversions: body-relative (the kinematic model) <-> horizon-relative (MAVLink).

The kinematic model wants ``G_R_Gt``, the camera's rotation relative to the gimbal base on the body. A stabilised
gimbal takes and reports roll and pitch relative to the horizon and yaw relative to the vehicle heading, i.e.
``V_R_Gt`` in the vehicle heading frame V (earth rotated to the vehicle's heading, z down; MAVLink's "vehicle
frame"). With the vehicle's roll phi and pitch theta (``V_R_B = Ry(theta) Rx(phi)``):

    B_R_Gt = (Ry(theta) Rx(phi)).T @ V_R_Gt,    G_R_Gt = G_R_B @ B_R_Gt

and setpoints go the other way. These are the only conversions between the two; call them at the timestamp of the
frame the angles belong to.
"""

from __future__ import annotations

import numpy as np

from microinspect.geometry.transforms import rot_x, rot_y


def V_R_B_from_roll_pitch(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """The body's rotation relative to its heading frame, ``V_R_B = Ry(pitch) Rx(roll)`` (3, 3)."""
    return rot_y(pitch_rad) @ rot_x(roll_rad)


def body_from_horizon(V_R_Gt, vehicle_roll_rad: float, vehicle_pitch_rad: float, G_R_B=None) -> np.ndarray:
    """A horizon-relative gimbal attitude ``V_R_Gt`` (3, 3) to the body-relative ``G_R_Gt`` (3, 3)."""
    B_R_Gt = V_R_B_from_roll_pitch(vehicle_roll_rad, vehicle_pitch_rad).T @ np.asarray(V_R_Gt, dtype=float)
    return B_R_Gt if G_R_B is None else np.asarray(G_R_B, dtype=float) @ B_R_Gt


def horizon_from_body(G_R_Gt, vehicle_roll_rad: float, vehicle_pitch_rad: float, G_R_B=None) -> np.ndarray:
    """A body-relative gimbal attitude ``G_R_Gt`` (3, 3) to the horizon-relative ``V_R_Gt`` (3, 3)."""
    B_R_Gt = np.asarray(G_R_Gt, dtype=float)
    if G_R_B is not None:
        B_R_Gt = np.asarray(G_R_B, dtype=float).T @ B_R_Gt
    return V_R_B_from_roll_pitch(vehicle_roll_rad, vehicle_pitch_rad) @ B_R_Gt
