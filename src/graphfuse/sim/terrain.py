"""Ground with ramps: a smooth height field h(x, y) and the rover's 3D attitude on it.

A ramp (`[[world.ground.ramp]]`) is an infinite band across the horizontal unit direction
u = (cos a, sin a), a = `direction_deg`: along u the ground rises by `rise` metres between the distances
`start` and `end` (measured from the map origin along u), blended with the quintic smootherstep

    S(q) = 10 q^3 - 15 q^4 + 6 q^5,   q = clip((u . p - start) / L, 0, 1),   L = end - start.

S is C2 (slope and curvature continuous), so the rover's angular velocity stays continuous and its angular
and linear accelerations finite. The ground is the sum of the ramps:

    h = sum_i rise_i S(q_i),  grad h = sum_i rise_i S'(q_i) / L_i u_i,  Hess h = sum_i rise_i S''(q_i) / L_i^2 u_i u_i^T

The steepest slope of one ramp is S'(1/2) rise / L = 15/8 rise / L (at its middle).

Attitude: the route gives the horizontal path and the heading psi (the yaw of REP-103 roll-pitch-yaw). On
the surface the body axes are

    x_b = (cos psi, sin psi, d) / |.|,  d = grad h . (cos psi, sin psi)   (forward, along the surface)
    z_b = (-h_x, -h_y, 1) / |.|                                           (the surface normal)
    y_b = z_b x x_b

so x_b is tangent to the ground (x_b . z_b = 0) and its horizontal part points along psi: the yaw of
R = [x_b y_b z_b] is psi, its pitch follows the slope along the heading and its roll the slope across it.
The body angular velocity is the vee of R^T dR/dt, written with the derivative of a normalised vector
d(a/|a|) = (I - a^ a^T) da / |a|:  w_x = z_b . dy_b,  w_y = x_b . dz_b,  w_z = y_b . dx_b.
"""
from __future__ import annotations

import numpy as np

MAX_SLOPE = 1.0          # 45 degrees: steeper ground is no place for a wheeled rover (and is refused)


def smootherstep(q):
    """S, S', S'' of the quintic smootherstep at q in [0, 1] (derivatives with respect to q)."""
    q = np.clip(q, 0.0, 1.0)
    return (q ** 3 * (10.0 - 15.0 * q + 6.0 * q * q), 30.0 * q * q * (1.0 - q) ** 2,
            60.0 * q * (1.0 - q) * (1.0 - 2.0 * q))


class Terrain:
    """The height field of the validated `world.ground.ramp` list."""

    def __init__(self, ramps: list[dict]):
        self.ramps = [(np.radians(r["direction_deg"]), r["start"], r["end"], r["rise"]) for r in ramps]

    def __bool__(self) -> bool:
        return bool(self.ramps)

    def evaluate(self, x, y):
        """h, (h_x, h_y), (h_xx, h_xy, h_yy) at points (x, y) (equal-shaped arrays)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        h = np.zeros_like(x)
        hx, hy, hxx, hxy, hyy = (np.zeros_like(x) for _ in range(5))
        for a, start, end, rise in self.ramps:
            ux, uy = np.cos(a), np.sin(a)
            L = end - start
            S, dS, ddS = smootherstep((ux * x + uy * y - start) / L)
            h += rise * S
            g, c = rise * dS / L, rise * ddS / L ** 2     # slope and curvature along u
            hx += g * ux
            hy += g * uy
            hxx += c * ux * ux
            hxy += c * ux * uy
            hyy += c * uy * uy
        return h, (hx, hy), (hxx, hxy, hyy)

    def height(self, x, y):
        return self.evaluate(x, y)[0]


def _unit(a):
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a / n, n


def attitude(yaw, w, v, vd, grad, hess):
    """Surface-following attitude of a rover at heading `yaw` moving forward at horizontal speed `v`.

    Inputs (n,): yaw, yaw rate w, horizontal speed v and its derivative vd; grad = (h_x, h_y) and
    hess = (h_xx, h_xy, h_yy) at the rover's position. Returns (R (n,3,3) map <- base_link, body angular
    velocity (n,3), horizontal + vertical world acceleration (n,3), forward speed along the surface (n,))."""
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = grad
    hxx, hxy, hyy = hess
    vx, vy = v * c, v * s                                   # horizontal velocity
    ax, ay = vd * c - v * s * w, vd * s + v * c * w         # horizontal acceleration (tangential + centripetal)
    dhx, dhy = hxx * vx + hxy * vy, hxy * vx + hyy * vy     # d(grad h)/dt = Hess h . v
    d = hx * c + hy * s                                     # slope along the heading
    dd = dhx * c + dhy * s + (-hx * s + hy * c) * w
    X = np.stack([c, s, d], axis=-1)
    dX = np.stack([-s * w, c * w, dd], axis=-1)
    N = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
    dN = np.stack([-dhx, -dhy, np.zeros_like(hx)], axis=-1)
    xb, nX = _unit(X)
    zb, nN = _unit(N)
    dxb = (dX - xb * np.sum(xb * dX, -1, keepdims=True)) / nX
    dzb = (dN - zb * np.sum(zb * dN, -1, keepdims=True)) / nN
    yb = np.cross(zb, xb)
    dyb = np.cross(dzb, xb) + np.cross(zb, dxb)
    R = np.stack([xb, yb, zb], axis=-1)                     # columns: the body axes in the map frame
    omega = np.stack([np.sum(zb * dyb, -1), np.sum(xb * dzb, -1), np.sum(yb * dxb, -1)], axis=-1)
    az = hxx * vx * vx + 2.0 * hxy * vx * vy + hyy * vy * vy + hx * ax + hy * ay   # z'' = v^T H v + grad h . a
    acc = np.stack([ax, ay, az], axis=-1)
    return R, omega, acc, v * nX[:, 0]                      # |(v c, v s, v d)| = v |X|
