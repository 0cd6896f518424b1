"""The complementary estimate: attitude by complementary filtering on SO(3)
(``tofmap.nav.attitude``) fused with the firmware's, velocity and position from the
integrated acceleration complemented by the odometry and the ultrasonic altitude."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.integrate import cumulative_trapezoid
from scipy.spatial.transform import Rotation

from tofmap.nav import attitude as att
from tofmap.nav.config import NavConfig
from tofmap.nav.filters import iir_lowpass, moving_average, single_pole
from tofmap.nav.inputs import (CARRY_ATTITUDE_GAP_S, GRAVITY_W, NavInputs, NavResult, hard_iron_from_turns,
                               hard_iron_note, odometry_accel_world)
from tofmap.nav.yaw_steps import FIRMWARE, MAGNETOMETER, find_yaw_steps, remove_steps, step_correction, step_notes

#: AR.Drone control states in which it sits on the ground (default, init, landed);
#: its firmware attitude jumps when it leaves or enters them
LANDED_STATES = (0, 1, 2)
#: low-pass (Hz) on the ultrasonic altitude before it is differentiated into a vertical velocity
ALTITUDE_RATE_CUTOFF_HZ = 2.0


def firmware_attitude(firmware: np.ndarray, state: np.ndarray | None, reference: Rotation,
                      window: int) -> Rotation:
    """The firmware's roll/pitch/yaw as rotations, moving-averaged over ``window``
    samples (yaw through sin/cos, so the wrap does not smear), with the AR.Drone's jump
    where it leaves or enters the landed states removed: after each such transition
    the firmware is re-aligned so that its offset to ``reference`` carries on. (Yaw
    steps at any time: ``tofmap.nav.yaw_steps``, removed before.)"""
    roll = moving_average(firmware[:, 0], window)
    pitch = moving_average(firmware[:, 1], window)
    yaw = np.arctan2(moving_average(np.sin(firmware[:, 2]), window), moving_average(np.cos(firmware[:, 2]), window))
    fw = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    if state is None:
        return fw
    landed = np.isin(state, LANDED_STATES)
    changes = np.flatnonzero(np.diff(landed.astype(int))) + 1
    if not len(changes):
        return fw
    n = max(window, 20)
    quats = fw.as_quat()
    total = Rotation.identity()
    bounds = np.concatenate([changes, [len(fw)]])
    for start, stop in zip(bounds[:-1], bounds[1:]):
        before = slice(max(start - n, 0), start)
        after = slice(start, min(start + n, stop))
        off_before = (reference[before] * (total * fw[before]).inv()).mean()
        off_after = (reference[after] * (total * fw[after]).inv()).mean()
        total = off_before.inv() * off_after * total  # the offset just after equals the one just before
        quats[start:stop] = (total * fw[start:stop]).as_quat()
    return Rotation.from_quat(quats)


def gyro_yaw(inp: NavInputs) -> np.ndarray:
    """(N,) rad: the yaw of the integrated gyro per gap-free stretch (from the
    accelerometer's tilt and yaw 0 at its start; NaN outside the stretches)."""
    out = np.full(len(inp.t), np.nan)
    for seg in inp.segments:
        f = inp.accel[seg][:max(2, min(seg.stop - seg.start, int(0.5 * inp.rate_hz)))]
        roll0, pitch0 = (a[0] for a in att.tilt_from_accel(f.mean(axis=0, keepdims=True)))
        r = att.integrate_gyro(inp.t[seg], inp.gyro[seg], Rotation.from_euler("ZYX", [0.0, pitch0, roll0]))
        out[seg] = r.as_euler("ZYX")[:, 0]
    return out


def heading_steps(inp: NavInputs, hard_iron: np.ndarray | None, ref: np.ndarray) -> list:
    """Steps of the magnetometer heading (levelled by the accelerometer's tilt, less
    ``hard_iron``) against the gyro yaw ``ref`` (``tofmap.nav.yaw_steps``)."""
    roll, pitch = att.tilt_from_accel(inp.accel)
    heading = att.heading_from_mag(inp.mag - (0.0 if hard_iron is None else hard_iron), roll, pitch)
    return find_yaw_steps(inp.t, heading, ref, inp.segments, inp.rate_hz, MAGNETOMETER)


def complementary_estimate(inp: NavInputs, cfg: NavConfig) -> NavResult:
    """Attitude by complementary filtering on SO(3) (``tofmap.nav.attitude``), fused
    with the firmware estimate; velocity and position by ``velocity_position``. Steps
    of the firmware yaw and the magnetometer heading against the gyro are removed
    first (``tofmap.nav.yaw_steps``; listed in ``inp.yaw_steps`` and the notes)."""
    n = len(inp.t)
    firmware, steps = inp.firmware, []
    ref = gyro_yaw(inp) if inp.firmware is not None or inp.mag is not None else None
    if firmware is not None:
        steps = find_yaw_steps(inp.t, firmware[:, 2], ref, inp.segments, inp.rate_hz, FIRMWARE)
        if steps:
            firmware = firmware.copy()
            firmware[:, 2] = remove_steps(firmware[:, 2], steps)
    q = {k: np.full((n, 4), np.nan) for k in ("gyro", "accel_mag", "imu")}
    x = cfg.complementary_x
    hard_iron, mag_corr_all = None, None
    if inp.mag is not None:
        fit = not (inp.calibration is not None and inp.calibration.mag_hard_iron is not None)
        hard_iron = hard_iron_from_turns(inp, note=False) if fit else None
        mag_steps = heading_steps(inp, hard_iron, ref)
        if mag_steps and fit:  # the fit re-done with the heading's steps as stretch boundaries, the steps re-measured
            hard_iron = hard_iron_from_turns(inp, cuts=[s.index for s in mag_steps], note=False)
            mag_steps = heading_steps(inp, hard_iron, ref)
        if fit:
            inp.notes.append(hard_iron_note(hard_iron))
        if mag_steps:
            steps += mag_steps
            mag_corr_all = step_correction(n, mag_steps)
    yaw0 = None
    if firmware is not None and np.isfinite(firmware[:, 2]).any():
        yaw0 = float(firmware[np.isfinite(firmware[:, 2])][0, 2])
    yaw_offset = None  # magnetic heading → world yaw, fixed for the whole recording
    prev_end: Rotation | None = None
    yaw_fw_offset = 0.0
    for seg in inp.segments:
        ts, f, w = inp.t[seg], inp.accel[seg], inp.gyro[seg]
        head = slice(0, max(2, min(len(ts), int(0.5 * inp.rate_hz))))
        fw = firmware[seg] if firmware is not None else None
        m = None if inp.mag is None else inp.mag[seg] - (0.0 if hard_iron is None else hard_iron)
        if prev_end is None:
            roll0, pitch0 = (a[0] for a in att.tilt_from_accel(f[head].mean(axis=0, keepdims=True)))
            initial = Rotation.from_euler("ZYX", [yaw0 or 0.0, pitch0, roll0])
        else:  # after a gap: tilt carries on (or restarts from gravity after a long one) ...
            _, pitch0, roll0 = prev_end.as_euler("ZYX")
            if ts[0] - inp.t[seg.start - 1] >= CARRY_ATTITUDE_GAP_S:
                roll0, pitch0 = (a[0] for a in att.tilt_from_accel(f[head].mean(axis=0, keepdims=True)))
            # ... and heading restarts from the absolute references, which saw the gap's turning
            if m is not None and yaw_offset is not None:
                heading = att.heading_from_mag(m[head], np.full(len(m[head]), roll0), np.full(len(m[head]), pitch0))
                if mag_corr_all is not None:
                    heading -= mag_corr_all[seg][head]
                start_yaw = float(np.angle(np.mean(np.exp(1j * (heading + yaw_offset)))))
            elif fw is not None:
                start_yaw = float(fw[0, 2]) + yaw_fw_offset
            else:
                start_yaw = prev_end.as_euler("ZYX")[0]
            initial = Rotation.from_euler("ZYX", [start_yaw, pitch0, roll0])
        r_gyro = att.integrate_gyro(ts, w, initial)
        if inp.odometry is not None and cfg.velocity_aided_tilt:
            f = f - r_gyro.inv().apply(odometry_accel_world(inp, r_gyro, seg))
        yaw_fallback = fw[:, 2] if fw is not None else r_gyro.as_euler("ZYX")[:, 0]
        mag_corr = None if mag_corr_all is None else mag_corr_all[seg]  # the heading's steps (rad)
        if m is not None and yaw_offset is None:
            eul = att.attitude_from_accel_mag(f[head], None).as_euler("ZYX")
            heading = att.heading_from_mag(m[head], eul[:, 2], eul[:, 1])
            if mag_corr is not None:
                heading = heading - mag_corr[head]
            ref_yaw = r_gyro.as_euler("ZYX")[head, 0]  # the world yaw: first firmware yaw, else 0
            if yaw0 is None:
                ref_yaw = heading  # without firmware, world yaw zero is magnetic north
            yaw_offset = float(np.angle(np.mean(np.exp(1j * (ref_yaw - heading)))))
        offset = (yaw_offset or 0.0) if mag_corr is None else (yaw_offset or 0.0) - mag_corr  # step-free heading
        r_meas = att.attitude_from_accel_mag(f, m, offset, yaw_fallback=yaw_fallback)
        trust = att.accel_trust(f, cfg.accel_trust_width_g)
        r_imu = att.complementary(r_gyro, r_meas, x, cfg.zero_phase, trust)
        q["gyro"][seg], q["accel_mag"][seg], q["imu"][seg] = r_gyro.as_quat(), r_meas.as_quat(), r_imu.as_quat()
        prev_end = r_imu[-1]
        if fw is not None:  # the firmware's yaw against ours at the end, for a restart after a gap
            yaw_fw_offset = float(np.angle(np.exp(1j * (r_imu[-1].as_euler("ZYX")[0] - fw[-1, 2]))))
    q["fused"] = q.pop("imu")
    inp.yaw_steps = sorted(steps, key=lambda s: (s.source, s.index))
    inp.notes += step_notes(inp.yaw_steps)
    if firmware is not None:  # over the whole recording, so that its jumps are removed once
        r_imu = Rotation.from_quat(_fill(q["fused"]))
        r_fw = firmware_attitude(firmware, inp.state, r_imu, cfg.firmware_window)
        q["firmware"] = r_fw.as_quat()
        if cfg.w_tilt < 1.0 or cfg.w_yaw < 1.0:
            q["fused"] = att.blend_tilt_yaw(r_fw, r_imu, cfg.w_tilt, cfg.w_yaw).as_quat()
    return _result(inp, cfg, q, "complementary")


def _fill(qs: np.ndarray) -> np.ndarray:
    return pd.DataFrame(qs).ffill().bfill().to_numpy()


def _result(inp: NavInputs, cfg: NavConfig, q: dict[str, np.ndarray], method: str) -> NavResult:
    if np.isnan(q["fused"]).any():
        inp.notes.append(f"{int(np.isnan(q['fused']).any(axis=1).sum())} samples in stretches too short to "
                         "filter: attitude held")
    rot = Rotation.from_quat(_fill(q["fused"]))
    vel, pos = velocity_position(inp, rot, cfg)
    eul = rot.as_euler("ZYX")
    states = pd.DataFrame({"t": inp.t, "roll": eul[:, 2], "pitch": eul[:, 1], "yaw": eul[:, 0]})
    states[["qx", "qy", "qz", "qw"]] = rot.as_quat()
    states[["vx", "vy", "vz"]] = vel
    states[["x", "y", "z"]] = pos
    seg_id = np.zeros(len(inp.t), dtype=int)
    for k, seg in enumerate(inp.segments):
        seg_id[seg] = k
    states["segment"] = seg_id
    sources = {k: Rotation.from_quat(_fill(v)) for k, v in q.items() if not np.isnan(v).all()}
    return NavResult(states, sources, inp, method)


def velocity_position(inp: NavInputs, rot: Rotation, cfg: NavConfig) -> tuple[np.ndarray, np.ndarray]:
    """World velocity and position: integrated acceleration (R·f + g) complemented by
    the odometry velocity (horizontal) and the ultrasonic altitude (vertical), weight
    ``cfg.velocity_y`` per sample; zero velocity over the still period."""
    n = len(inp.t)
    a_w = rot.apply(inp.accel) + GRAVITY_W
    odo_w = None
    if inp.odometry is not None and cfg.velocity_y > 0:
        odo_w = rot.apply(np.nan_to_num(np.column_stack([inp.odometry, np.zeros(n)])))
    still_end = inp.still[1] if inp.still is not None else -math.inf
    alt = inp.altitude
    vel, pos = np.zeros((n, 3)), np.zeros((n, 3))
    last_v, last_p = np.zeros(3), np.zeros(3)
    alpha = 1.0 - cfg.velocity_y
    base = None
    if alt is not None and np.isfinite(alt).any():
        base = alt[np.isfinite(alt)][0]
    for seg in inp.segments:
        ts = inp.t[seg]
        a = a_w[seg].copy()
        still = ts <= still_end
        a[still] = 0.0
        v0 = last_v
        v = v0 + cumulative_trapezoid(a, ts, axis=0, initial=0.0)
        if odo_w is not None:
            err = odo_w[seg][:, :2] - v[:, :2]
            err[still] = -v[still, :2]
            v[:, :2] += single_pole(err, alpha, cfg.zero_phase)
        z_meas = None
        if base is not None and np.isfinite(alt[seg]).sum() >= 4 and inp.rate_hz / 2 > ALTITUDE_RATE_CUTOFF_HZ:
            a_seg = alt[seg]
            ok = np.isfinite(a_seg)
            z_meas = np.interp(ts, ts[ok], a_seg[ok]) - base
            # the altitude's rate (low-passed) steadies the vertical velocity, as odometry does the horizontal
            vz_meas = np.gradient(iir_lowpass(z_meas, ALTITUDE_RATE_CUTOFF_HZ, inp.rate_hz), ts)
            err = vz_meas - v[:, 2]
            err[still] = -v[still, 2]
            v[:, 2] += single_pole(err, alpha, cfg.zero_phase)
        v[still] = 0.0
        p0 = last_p
        p = p0 + cumulative_trapezoid(v, ts, axis=0, initial=0.0)
        if z_meas is not None:
            p[:, 2] += single_pole(z_meas - p[:, 2], alpha, cfg.zero_phase)
        vel[seg], pos[seg] = v, p
        last_v, last_p = v[-1], p[-1]
        # samples dropped between stretches (a lone sample, a repeated stamp) hold the last state
        nxt = next((s.start for s in inp.segments if s.start > seg.start), n)
        vel[seg.stop:nxt], pos[seg.stop:nxt] = last_v, last_p
    return vel, pos
