"""The commanded route as a piecewise-analytic motion profile of a differential-drive rover.

Every segment starts and ends at rest and follows a trapezoidal (or triangular) profile under the
acceleration limits, so the travelled distance s(t) and heading theta(t) are exact closed-form functions of t
(piecewise quadratic). Position is then integrated numerically from them (see simulate.py). On ground with
ramps, s and theta describe the horizontal path: s is horizontal distance and theta the heading (yaw).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Profile:
    """Trapezoidal profile of a displacement D >= 0 with peak rate vmax and acceleration a."""

    D: float
    vmax: float
    a: float

    def __post_init__(self):
        if self.D <= 0:
            self.ta, self.tc, self.vp = 0.0, 0.0, 0.0
        elif self.D >= self.vmax ** 2 / self.a:
            self.vp = self.vmax
            self.ta = self.vmax / self.a
            self.tc = (self.D - self.vmax ** 2 / self.a) / self.vmax
        else:
            self.vp = np.sqrt(self.D * self.a)
            self.ta = self.vp / self.a
            self.tc = 0.0
        self.duration = 2 * self.ta + self.tc

    def evaluate(self, t):
        """(displacement, rate, rate derivative) at local times t in [0, duration]."""
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        a, ta, tc, vp = self.a, self.ta, self.tc, self.vp
        t2 = t - ta - tc
        acc, cru = t < ta, (t >= ta) & (t < ta + tc)
        pos = np.where(acc, 0.5 * a * t ** 2,
                       np.where(cru, 0.5 * a * ta ** 2 + vp * (t - ta),
                                0.5 * a * ta ** 2 + vp * tc + vp * t2 - 0.5 * a * t2 ** 2))
        rate = np.where(acc, a * t, np.where(cru, vp, vp - a * t2))
        drate = np.where(acc, a, np.where(cru, 0.0, -a))
        end = t >= self.duration
        return (np.where(end, self.D, pos), np.where(end, 0.0, np.maximum(rate, 0.0)),
                np.where(end, 0.0, drate))


@dataclass
class Segment:
    kind: str
    profile: Profile
    ds: float        # metres of forward travel per unit of displacement
    dtheta: float    # radians of heading change per unit of displacement

    @property
    def duration(self) -> float:
        return self.profile.duration


def build_segments(route: dict) -> list[Segment]:
    """Expand the validated [route] table (initial hold, segments x repeat) into motion segments."""
    a_lin, a_ang = route["max_accel"], route["max_angular_accel"]
    out: list[Segment] = []
    if route["initial_hold"] > 0:
        out.append(Segment("hold", Profile(route["initial_hold"], 1.0, 1.0), 0.0, 0.0))
    for _ in range(route["repeat"]):
        for seg in route["segment"]:
            k = seg["kind"]
            if k == "hold":
                # A hold is a "displacement" of its duration at rate 1 with zero motion.
                out.append(Segment(k, _hold_profile(seg["duration"]), 0.0, 0.0))
            elif k == "straight":
                out.append(Segment(k, Profile(seg["distance"], seg["speed"], a_lin), 1.0, 0.0))
            elif k == "arc":
                angle = np.radians(seg["angle_deg"])
                R = seg["radius"]
                a = min(a_lin, a_ang * R)          # respect both limits along the arc
                out.append(Segment(k, Profile(R * abs(angle), seg["speed"], a), 1.0, np.sign(angle) / R))
            elif k == "turn":
                angle = np.radians(seg["angle_deg"])
                out.append(Segment(k, Profile(abs(angle), seg["angular_speed"], a_ang), 0.0, np.sign(angle)))
    return out


class _HoldProfile(Profile):
    def __post_init__(self):
        self.ta, self.tc, self.vp, self.duration = 0.0, self.D, 0.0, self.D

    def evaluate(self, t):
        z = np.zeros_like(np.asarray(t, float))
        return z, z, z


def _hold_profile(duration: float) -> Profile:
    return _HoldProfile(duration, 1.0, 1.0)


def motion(segments: list[Segment], t):
    """At sorted global times t (s from start): s, theta (relative to start), v, w, vdot, wdot.

    After the last segment the rover stays at rest."""
    t = np.asarray(t, float)
    starts = np.concatenate([[0.0], np.cumsum([s.duration for s in segments])])
    s0 = np.concatenate([[0.0], np.cumsum([s.profile.D * s.ds for s in segments])])
    th0 = np.concatenate([[0.0], np.cumsum([s.profile.D * s.dtheta for s in segments])])
    out = [np.zeros_like(t) for _ in range(6)]
    sv, thv, v, w, vd, wd = out
    bounds = np.searchsorted(t, starts, side="left")
    for i, seg in enumerate(segments):
        lo, hi = bounds[i], bounds[i + 1]
        if hi <= lo:
            continue
        pos, rate, drate = seg.profile.evaluate(t[lo:hi] - starts[i])
        sv[lo:hi] = s0[i] + pos * seg.ds
        thv[lo:hi] = th0[i] + pos * seg.dtheta
        v[lo:hi], w[lo:hi] = rate * seg.ds, rate * seg.dtheta
        vd[lo:hi], wd[lo:hi] = drate * seg.ds, drate * seg.dtheta
    tail = bounds[-1]
    sv[tail:], thv[tail:] = s0[-1], th0[-1]
    return sv, thv, v, w, vd, wd


def route_duration(segments: list[Segment]) -> float:
    return float(sum(s.duration for s in segments))
