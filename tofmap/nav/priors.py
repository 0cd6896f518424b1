"""Navigation priors of the registration: the navigation's camera poses at the frame
times (``navigation_camera_poses``: T_WC = T_WB · T_BC) or, where there is only an
accelerometer, a tilt-only prior (``tilt_prior_poses``, ``tilt_information``)."""
from __future__ import annotations

import numpy as np

from tofmap.nav.inputs import NavResult
from tofmap.nav.tilt import estimate_tilt
from tofmap.read.recording import Recording
from tofmap.sync import nav_poses_at


def navigation_camera_poses(rec: Recording, nav: NavResult, time_offset_s: float, max_gap_s: float):
    """Navigation camera poses T_WC = T_WB · T_BC at the frame times, and the covered mask."""
    T_WB, covered = nav_poses_at(nav.states, rec.frames.timestamps, time_offset_s, max_gap_s)
    return T_WB @ rec.camera.T_body_camera, covered


def tilt_prior_poses(rec: Recording, time_offset_s: float, max_gap_s: float):
    """An accelerometer-only prior (``tofmap.nav.tilt``) at the frame times: the tilt
    estimate, camera poses T_WC (tilt only: yaw arbitrary, position at the origin),
    the covered mask and the per-frame information (tilt only). Camera-axis
    accelerometers (TUM) are the camera; body-axis ones go through the mounting."""
    nav = estimate_tilt(rec.navdata)
    states = nav.states.assign(x=0.0, y=0.0, z=0.0)  # position unknown: the origin
    T_WS, covered = nav_poses_at(states, rec.frames.timestamps, time_offset_s, max_gap_s)
    T_SC = rec.camera.T_body_camera if rec.navdata.axes == "body" else np.eye(4)
    T_WC = T_WS @ T_SC
    T_WC[:, :3, 3] = 0.0
    sigma = np.interp(rec.frames.timestamps - time_offset_s, nav.states["t"].to_numpy(),
                      nav.states["tilt_sigma_rad"].to_numpy())
    return nav, T_WC, covered, tilt_information(sigma)


def tilt_information(sigma_rad: np.ndarray) -> np.ndarray:
    """(N, 6, 6) information of a tilt-only prior: 1/σ² on the rotations about the
    world's horizontal axes x and y, nothing on yaw and translation."""
    sigma = np.asarray(sigma_rad, dtype=float)
    out = np.zeros((len(sigma), 6, 6))
    out[:, 0, 0] = out[:, 1, 1] = 1.0 / sigma ** 2
    return out
