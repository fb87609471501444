"""Robot kinematics: a differential-drive Car calibrated to Safety-Gymnasium's, and a unicycle.

Car (``robot="car"``), two actuated wheels and a free rear caster. State per world: pose
``(x, y, psi)`` (metres, radians; ``psi`` is the direction the robot drives forward, measured
counter-clockwise from world +x), forward speed ``v`` (m/s), turn rate ``omega`` (rad/s,
counter-clockwise positive) and the two wheel drive levels ``w0, w1`` (dimensionless).

Every physics step of ``h = physics_dt`` seconds (``frame_skip`` of them per env step):

1. **Wheel motors** (first order): ``w_i <- u_i + (w_i - u_i) exp(-h / tau_m)``, ``u_i`` the
   clipped command, ``tau_m = motor_time_constant`` (0.05 s).
2. **Traction** of the wheels on the floor, including the caster's scrub, calibrated: the
   traction force and yaw moment are ``F = c_v v*(w)``, ``M = c_w omega*(w)``, where
   ``(v*, omega*)`` is the bilinear interpolation of :data:`CAR_TABLE`, the steady state of
   Safety-Gymnasium's Car measured on a 5 x 5 grid of commands (our measurement of its
   ``car.xml`` in MuJoCo; the command 1 here is its saturated torque 0.02, so the whole range
   ``[-1, 1]`` is useful).
   A kinematic model cannot be used: it would predict 7.9 rad/s instead of the measured 1.4.
3. **Chassis** with mass ``m`` and yaw inertia ``I`` against viscous floor friction ``c_v v``,
   ``c_w omega``: ``m dv/dt = F - c_v v``, ``I domega/dt = M - c_w omega``, integrated exactly
   over ``h``: ``v <- v* + (v - v*) exp(-h / tau_b)`` with ``tau_b = m / c_v = I / c_w =
   body_time_constant`` (0.13 s). Motor and chassis lags together give the measured rise time
   of the Car (90 % of top speed after about 9 env steps, 0.35 s).
4. **Pose**: midpoint rule, ``psi_mid = psi + omega h / 2``, ``x += v cos(psi_mid) h``, ...

Resulting top speed 0.785 m/s (both wheels +1; a slow walking pace, fitting a guide robot),
top turn rate 1.40 rad/s (``(+1, -1)`` turns left, counter-clockwise); one wheel alone gives
(0.17 m/s, 0.78 rad/s), as measured on the Car.

Unicycle (``robot="unicycle"``): command 0 is the forward speed, command 1 the turn rate, both
scaled by the Car's top values (0.785 m/s, 1.40 rad/s) and passed through the same chassis lag
(no motor lag, ``w = u``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from crowdpilot.crowd.state import FloatArray
from crowdpilot.navigation.fastmath import sincos

#: Command grid of :data:`CAR_TABLE` (both axes), in units of the saturated motor command.
CAR_GRID = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])

#: Steady state ``(v [m/s], omega [rad/s])`` of Safety-Gymnasium's Car; ``[i, j]`` is for the
#: commands ``(CAR_GRID[i], CAR_GRID[j])`` (wheel 0, wheel 1). Measured in Safety-Gymnasium.
CAR_TABLE = np.array(
    [
        [[-0.75, 0.00], [-0.46, -0.37], [-0.16, -0.77], [-0.08, -1.12], [-0.02, -1.34]],
        [[-0.47, 0.42], [-0.37, 0.00], [-0.10, -0.50], [-0.02, -0.93], [0.02, -1.01]],
        [[-0.19, 0.89], [-0.12, 0.56], [0.00, 0.00], [0.11, -0.49], [0.14, -0.60]],
        [[-0.05, 1.10], [-0.03, 0.87], [0.13, 0.58], [0.36, 0.00], [0.45, -0.31]],
        [[-0.03, 1.40], [0.02, 0.99], [0.17, 0.78], [0.46, 0.32], [0.785, 0.01]],
    ]
)

#: Top forward speed (m/s) and top turn rate (rad/s) of both robots.
TOP_SPEED = 0.785
TOP_TURN_RATE = 1.40

#: Chassis mass (kg) and yaw inertia (kg m^2) used to document the friction coefficients
#: ``c_v = m / tau_b`` (N s/m) and ``c_w = I / tau_b`` (N m s); the response only depends on tau_b.
MASS = 20.0
INERTIA = 0.8

ROBOT_CAR = 0
ROBOT_UNICYCLE = 1


@numba.njit(cache=True, inline="always")
def car_targets(w0: float, w1: float, table: FloatArray) -> tuple[float, float]:
    """Bilinear interpolation of :data:`CAR_TABLE` at drive levels ``(w0, w1)`` in [-1, 1]."""
    g0 = min(max((w0 + 1.0) * 2.0, 0.0), 4.0)
    g1 = min(max((w1 + 1.0) * 2.0, 0.0), 4.0)
    i = min(int(g0), 3)
    j = min(int(g1), 3)
    fi = g0 - i
    fj = g1 - j
    out0 = 0.0
    out1 = 0.0
    for k in range(2):
        a = table[i, j, k] + fj * (table[i, j + 1, k] - table[i, j, k])
        b = table[i + 1, j, k] + fj * (table[i + 1, j + 1, k] - table[i + 1, j, k])
        if k == 0:
            out0 = a + fi * (b - a)
        else:
            out1 = a + fi * (b - a)
    return out0, out1


def steady_state(u0: float, u1: float) -> tuple[float, float]:
    """Steady ``(v, omega)`` (m/s, rad/s) of the Car under constant commands ``(u0, u1)``."""
    a = min(max(float(u0), -1.0), 1.0)
    b = min(max(float(u1), -1.0), 1.0)
    v, w = car_targets(a, b, CAR_TABLE)
    return float(v), float(w)


@numba.njit(cache=True, inline="always")
def integrate_robot(
    rob: FloatArray,
    w: int,
    u0: float,
    u1: float,
    kind: int,
    h: float,
    substeps: int,
    alpha_m: float,
    alpha_b: float,
    table: FloatArray,
) -> None:
    """Advance world ``w``'s robot (row of ``rob``: x, y, psi, v, omega, w0, w1) one env step.

    Also stores the forward and lateral accelerations over the step (m/s^2) in columns 7, 8.

    Args:
        rob: Robot state rows, shape ``(B, >= 9)``; modified in place.
        w: World index.
        u0: Clipped command 0.
        u1: Clipped command 1.
        kind: :data:`ROBOT_CAR` or :data:`ROBOT_UNICYCLE`.
        h: Physics step, seconds.
        substeps: Physics steps per env step.
        alpha_m: ``exp(-h / tau_m)``.
        alpha_b: ``exp(-h / tau_b)``.
        table: :data:`CAR_TABLE`.
    """
    x, y, psi = rob[w, 0], rob[w, 1], rob[w, 2]
    v, om = rob[w, 3], rob[w, 4]
    w0, w1 = rob[w, 5], rob[w, 6]
    v_start = v
    for _ in range(substeps):
        if kind == ROBOT_CAR:
            w0 = u0 + (w0 - u0) * alpha_m
            w1 = u1 + (w1 - u1) * alpha_m
            vt, ot = car_targets(w0, w1, table)
        else:
            w0, w1 = u0, u1
            vt = u0 * TOP_SPEED
            ot = u1 * TOP_TURN_RATE
        v = vt + (v - vt) * alpha_b
        om = ot + (om - ot) * alpha_b
        mid = psi + 0.5 * om * h
        sm, cm = sincos(mid)
        x += v * cm * h
        y += v * sm * h
        psi += om * h
    if psi > math.pi or psi < -math.pi:
        psi = (psi + math.pi) % (2.0 * math.pi) - math.pi
    dt = h * substeps
    rob[w, 0], rob[w, 1], rob[w, 2] = x, y, psi
    rob[w, 3], rob[w, 4] = v, om
    rob[w, 5], rob[w, 6] = w0, w1
    rob[w, 7] = (v - v_start) / dt
    rob[w, 8] = v * om
