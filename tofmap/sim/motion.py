"""Ground-truth motion: position p_W(τ) (m) and ZYX Euler angles (yaw, pitch, roll)(τ)
(rad, yaw unwrapped) of the body frame B as degree-5 splines of τ, the seconds since
the start of the recording, so every derivative is exact.

Each scenario first samples smooth closed-form profiles on a 20 Hz grid and then
interpolates them; the splines *are* the ground truth. ``flight`` derives roll and pitch
by differential flatness (thrust along z_B ∥ a_W + g·e_z) before interpolating them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.trajectory import Trajectory
from tofmap.units import STANDARD_GRAVITY

GRID_S = 0.05          # spacing of the interpolation grid
MARGIN_S = 2.0         # the splines extend this far past the end of the recording

# AR.Drone control states
LANDED, FLYING, TAKING_OFF, LANDING = 2, 3, 6, 8


def smoothstep(u):
    """0 → 1 over u ∈ [0, 1] with zero 1st and 2nd derivatives at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


def smoothstep_integral(u):
    """∫₀ᵘ smoothstep: 0 for u ≤ 0, u − ½ for u ≥ 1."""
    v = np.clip(u, 0.0, 1.0)
    return v ** 4 * (2.5 - 3.0 * v + v * v) + np.maximum(np.asarray(u) - 1.0, 0.0)


def plateau_integral(tau, start: float, stop: float, ramp: float):
    """∫ of a rate that rises smoothly from 0 to 1 over [start, start + ramp] and falls
    back over [stop, stop + ramp]; total (stop − start)."""
    return ramp * (smoothstep_integral((tau - start) / ramp) - smoothstep_integral((tau - stop) / ramp))


def body_rate(euler: np.ndarray, euler_rate: np.ndarray) -> np.ndarray:
    """ω_B (rad/s, body axes) from ZYX angles (yaw ψ, pitch θ, roll φ) and their rates,
    for R_WB = Rz(ψ)·Ry(θ)·Rx(φ). Both (N, 3)."""
    _, th, ph = euler.T
    dps, dth, dph = euler_rate.T
    return np.column_stack([dph - dps * np.sin(th),
                            dth * np.cos(ph) + dps * np.cos(th) * np.sin(ph),
                            -dth * np.sin(ph) + dps * np.cos(th) * np.cos(ph)])


@dataclass
class Motion:
    """The body's true motion over τ ∈ [0, duration_s] (s since the recording start)."""

    scenario: str
    duration_s: float
    position_spline: BSpline      # τ → p_W (m)
    euler_spline: BSpline         # τ → (yaw, pitch, roll) (rad)
    state_bounds: np.ndarray      # τ where the AR.Drone state changes
    state_codes: np.ndarray       # len(state_bounds) + 1 codes
    events: dict[str, float]      # named instants τ (s), e.g. 'takeoff'

    def position(self, tau, nu: int = 0) -> np.ndarray:
        """p_W or its ``nu``-th derivative, (N, 3)."""
        return self.position_spline.derivative(nu)(tau) if nu else self.position_spline(tau)

    def euler(self, tau, nu: int = 0) -> np.ndarray:
        """(yaw, pitch, roll) or its ``nu``-th derivative, (N, 3), rad (rad/sⁿ)."""
        return self.euler_spline.derivative(nu)(tau) if nu else self.euler_spline(tau)

    def rotation(self, tau) -> Rotation:
        """R_WB (body → world)."""
        return Rotation.from_euler("ZYX", self.euler(tau))

    def body_rate(self, tau) -> np.ndarray:
        """ω_B (rad/s, body axes), (N, 3)."""
        return body_rate(self.euler(tau), self.euler(tau, 1))

    def specific_force(self, tau) -> np.ndarray:
        """f_B = R_WBᵀ (a_W − g_W) (m/s², body axes), (N, 3)."""
        a = self.position(tau, 2) + np.array([0.0, 0.0, STANDARD_GRAVITY])
        return self.rotation(tau).inv().apply(a)

    def state(self, tau) -> np.ndarray:
        return self.state_codes[np.searchsorted(self.state_bounds, tau, side="right")]

    def trajectory(self, t0: float, tau) -> Trajectory:
        """World ← body poses at true times t0 + τ."""
        tau = np.asarray(tau, float)
        return Trajectory(t0 + tau, self.position(tau), self.rotation(tau))


def _fit(scenario, duration, tau, pos, euler, bounds, codes, events) -> Motion:
    euler = np.column_stack([np.unwrap(euler[:, 0]), euler[:, 1], euler[:, 2]])
    return Motion(scenario, duration, make_interp_spline(tau, pos, k=5), make_interp_spline(tau, euler, k=5),
                  np.asarray(bounds, float), np.asarray(codes, int), events)


def _grid(duration: float) -> np.ndarray:
    return np.arange(0.0, duration + MARGIN_S + GRID_S / 2, GRID_S)


def workspace(still_s: float) -> Motion:
    """Rig on a chair at (0.8, 0.3, 1.0) m: still, one turn of +360° about z at 5 °/s
    (4 s rate ramps), still 5 s. State 3 throughout."""
    rate, ramp = np.radians(5.0), 4.0
    start = still_s
    stop = start + 2 * np.pi / rate
    duration = stop + ramp + 5.0
    tau = _grid(duration)
    pos = np.tile([0.8, 0.3, 1.0], (len(tau), 1))
    yaw = np.radians(-90.0) + rate * plateau_integral(tau, start, stop, ramp)
    euler = np.column_stack([yaw, np.zeros_like(tau), np.zeros_like(tau)])
    return _fit("workspace", duration, tau, pos, euler, [], [FLYING], {"turn_start": start, "turn_end": stop + ramp})


def yaw_holds(still_s: float) -> Motion:
    """The study's static attitude test: the rig on a chair at (0.8, 0.3, 1.0) m holds
    yaw 0° for the still period (at least 30 s), then is turned by +90° three times
    (10 °/s, 4 s rate ramps) and held 30 s at 90°, 180° and 270°. State 3 throughout."""
    rate, ramp, hold = np.radians(10.0), 4.0, 30.0
    turn = np.radians(90.0) / rate                       # plateau length of one turn
    first = max(still_s, 30.0)
    starts = [first + k * (turn + ramp + hold) for k in range(3)]
    duration = starts[-1] + turn + ramp + hold
    tau = _grid(duration)
    yaw = sum(rate * plateau_integral(tau, s0, s0 + turn, ramp) for s0 in starts)
    pos = np.tile([0.8, 0.3, 1.0], (len(tau), 1))
    euler = np.column_stack([yaw, np.zeros_like(tau), np.zeros_like(tau)])
    holds = [(0.0, first)] + [(s0 + turn + ramp, s0 + turn + ramp + hold) for s0 in starts]
    events = {f"hold{k}_{a}": v for k, h in enumerate(holds) for a, v in zip(("start", "end"), h)}
    return _fit("yaw-holds", duration, tau, pos, euler, [], [FLYING], events)


def hallway(still_s: float) -> Motion:
    """Rig pushed along +x at 0.35 m/s for 49 m (5 s ramps) from x = 4 m, 1 m up,
    with lateral sway, yaw and tilt wobble; still before and 5 s after. State 3."""
    speed, ramp = 0.35, 5.0
    start = still_s
    stop = start + 140.0
    duration = stop + ramp + 5.0
    tau = _grid(duration)
    env = smoothstep((tau - start) / ramp) - smoothstep((tau - stop) / ramp)   # 0 when still
    x = 4.0 + speed * plateau_integral(tau, start, stop, ramp)
    y = 0.08 * env * np.sin(2 * np.pi * (tau - start) / 9.0)
    z = 1.0 + 0.005 * env * np.sin(2 * np.pi * (tau - start) / 1.7)
    pos = np.column_stack([x, y, z])
    euler = np.radians(np.column_stack([3.0 * env * np.sin(2 * np.pi * (tau - start) / 6.3),
                                        0.4 * env * np.sin(2 * np.pi * (tau - start) / 2.3),
                                        0.3 * env * np.sin(2 * np.pi * (tau - start) / 3.1)]))
    return _fit("hallway", duration, tau, pos, euler, [], [FLYING], {"push_start": start, "push_end": stop + ramp})


def flatness_attitude(accel_w: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(yaw, pitch, roll) of a quadrotor whose thrust axis z_B ∥ a_W + g·e_z, given yaw."""
    z = accel_w + np.array([0.0, 0.0, STANDARD_GRAVITY])
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    y_c = np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)])
    x = np.cross(y_c, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    e = Rotation.from_matrix(np.stack([x, y, z], axis=2)).as_euler("ZYX")
    return np.column_stack([yaw, e[:, 1], e[:, 2]])


def flight(still_s: float) -> Motion:
    """Quadrotor in the room: landed at (0, −0.5, 0.1) m, take-off to 1.2 m (4 s), two
    figure-eights (1.2 × 0.5 m, 14 s each, yaw swinging ±46°), landing (4 s), landed."""
    ground, air = 0.1, 1.2
    takeoff = still_s
    loop_start, loop_stop, ramp = takeoff + 6.0, takeoff + 34.0, 3.0
    landing = loop_stop + ramp + 2.0
    landed = landing + 4.0
    duration = landed + 5.0
    tau = _grid(duration)
    phase = 2 * np.pi / 14.0 * plateau_integral(tau, loop_start, loop_stop, ramp)    # 0 → 4π
    z = ground + (air - ground) * (smoothstep((tau - takeoff) / 4.0) - smoothstep((tau - landing) / 4.0))
    pos = np.column_stack([1.2 * np.sin(phase), -0.5 + 1.0 * np.sin(phase) * np.cos(phase), z])
    yaw = 0.5 + 0.8 * np.sin(phase / 2.0)
    accel = make_interp_spline(tau, pos, k=5).derivative(2)(tau)
    euler = flatness_attitude(accel, yaw)
    return _fit("flight", duration, tau, pos, euler, [takeoff, takeoff + 4.0, landing, landed],
                [LANDED, TAKING_OFF, FLYING, LANDING, LANDED], {"takeoff": takeoff, "landing": landing,
                                                                 "touchdown": landed})


def wiggle(still_s: float) -> Motion:
    """Rig held by hand at (0.3, 0.2, 1.3) m facing −y (the counter and cabinets), still,
    then turned back and forth about all three axes for 40 s — yaw −90° + 12° sin(2π·0.2 τ)
    + 3° sin(2π·0.5 τ), pitch 6° sin(2π·0.3 τ), roll 5° sin(2π·0.37 τ), with a ±2 cm hand
    sway, faded in and out over 2 s — and still 5 s: the changing rotation rate that
    makes the clock offset between camera and navdata observable. State 3 throughout."""
    start, ramp, length = still_s, 2.0, 40.0
    stop = start + length
    duration = stop + 5.0
    tau = _grid(duration)
    u = tau - start
    env = smoothstep(u / ramp) - smoothstep((tau - stop + ramp) / ramp)       # 0 when still

    def sine(amplitude_deg: float, hz: float, phase: float = 0.0) -> np.ndarray:
        return np.radians(amplitude_deg) * np.sin(2 * np.pi * hz * u + phase)

    euler = np.column_stack([np.radians(-90.0) + env * (sine(12.0, 0.2) + sine(3.0, 0.5, 1.0)),
                             env * sine(6.0, 0.3, 0.5), env * sine(5.0, 0.37, 2.0)])
    sway = 0.02 * env[:, None] * np.column_stack([np.sin(2 * np.pi * 0.27 * u), np.sin(2 * np.pi * 0.43 * u + 1.0),
                                                  np.sin(2 * np.pi * 0.19 * u + 2.0)])
    pos = np.array([0.3, 0.2, 1.3]) + sway
    return _fit("wiggle", duration, tau, pos, euler, [], [FLYING], {"wiggle_start": start, "wiggle_end": stop})


def loop(still_s: float) -> Motion:
    """Rig carried down the hallway from its closed end and back, 1 m up: at (3, 0) m
    facing −x (the end wall 3 m ahead), still; a +180° turn in place at 30 °/s (2 s rate
    ramps); 5 m along +x at 0.5 m/s (2 s speed ramps); a second +180° turn while
    stepping 0.4 m to +y; 5 m back along −x — facing the end wall again, 0.4 m beside
    the start, so the last frames see what the first saw —; still 3 s. Yaw wobble ±1°.
    State 3 throughout."""
    speed, rate, ramp, leg, step = 0.5, np.radians(30.0), 2.0, 10.0, 0.4
    turn = float(np.pi / rate)                          # plateau of a 180° turn (s)
    turn0 = still_s
    out0 = turn0 + turn + ramp
    turn1 = out0 + leg + ramp
    back0 = turn1 + turn + ramp
    end = back0 + leg + ramp
    duration = end + 3.0
    tau = _grid(duration)
    x = 3.0 + speed * (plateau_integral(tau, out0, out0 + leg, ramp) - plateau_integral(tau, back0, back0 + leg, ramp))
    y = step * smoothstep((tau - turn1) / (turn + ramp))
    moving = smoothstep((tau - turn0) / ramp) - smoothstep((tau - end + ramp) / ramp)
    turned = plateau_integral(tau, turn0, turn0 + turn, ramp) + plateau_integral(tau, turn1, turn1 + turn, ramp)
    yaw = np.pi + rate * turned + np.radians(1.0) * moving * np.sin(2 * np.pi * (tau - turn0) / 5.3)
    pos = np.column_stack([x, y, np.ones_like(tau)])
    euler = np.column_stack([yaw, np.zeros_like(tau), np.zeros_like(tau)])
    return _fit("loop", duration, tau, pos, euler, [], [FLYING],
                {"turn_start": turn0, "out_start": out0, "second_turn_start": turn1, "back_start": back0,
                 "loop_end": end})


def door_loop(still_s: float) -> Motion:
    """Rig carried out of the room through its open door into the corridor outside and
    back (scene ``suite``), 1 m up, stopping between legs (each leg's position and yaw
    follow a smoothstep): from (−1, −1.15) m facing −x (the door 2 m ahead), still;
    through the door to the corridor's middle (−4.2, −1.15) m; turn +90° (facing −y);
    3.85 m to y = −5; turn +180°; 7.5 m to y = 2.5; turn +180°; 3.65 m back to y = −1.15;
    turn +90° (facing +x, the door); back through it to the start; turn +180° to face the
    door again — the view the recording began with —; still 3 s. State 3 throughout."""
    legs = [  # (seconds, x, y, yaw in degrees) at the end of each leg
        (11.0, -4.2, -1.15, 180.0), (4.0, -4.2, -1.15, 270.0), (11.0, -4.2, -5.0, 270.0),
        (6.0, -4.2, -5.0, 450.0), (18.0, -4.2, 2.5, 450.0), (6.0, -4.2, 2.5, 630.0),
        (11.0, -4.2, -1.15, 630.0), (4.0, -4.2, -1.15, 720.0), (11.0, -1.0, -1.15, 720.0),
        (6.0, -1.0, -1.15, 900.0)]
    duration = still_s + sum(leg[0] for leg in legs) + 3.0
    tau = _grid(duration)
    x, y, yaw = np.full_like(tau, -1.0), np.full_like(tau, -1.15), np.full_like(tau, np.radians(180.0))
    start, events = still_s, {}
    prev = (-1.0, -1.15, 180.0)
    for k, (seconds, *goal) in enumerate(legs):
        u = smoothstep((tau - start) / seconds)
        x += u * (goal[0] - prev[0])
        y += u * (goal[1] - prev[1])
        yaw += u * np.radians(goal[2] - prev[2])
        events[f"leg{k}_start"] = float(start)
        start += seconds
        prev = tuple(goal)
    events["loop_end"] = float(start)
    pos = np.column_stack([x, y, np.ones_like(tau)])
    euler = np.column_stack([yaw, np.zeros_like(tau), np.zeros_like(tau)])
    return _fit("door-loop", duration, tau, pos, euler, [], [FLYING], events)


SCENARIO_MOTIONS = {"workspace": workspace, "hallway": hallway, "flight": flight, "yaw-holds": yaw_holds,
                    "wiggle": wiggle, "loop": loop,
                    "door-loop": door_loop}


def build_motion(scenario: str, still_s: float) -> Motion:
    if scenario not in SCENARIO_MOTIONS:
        raise TofmapError(f"unknown scenario '{scenario}'; known: {', '.join(SCENARIO_MOTIONS)}")
    if not still_s >= 0:
        raise TofmapError(f"still period must be ≥ 0 s, got {still_s}")
    return SCENARIO_MOTIONS[scenario](float(still_s))
