"""The report's figures, each a function of one case's saved job results (JobData) returning a base64 PNG.

Plots only what the study saved: each job's log.npz (EstimateLog.load), series.npz (the evaluation's time series
and the truth at the same stamps) and metrics.json.
"""
from __future__ import annotations

import base64
import io
import json
import math
from pathlib import Path

import numpy as np

from graphfuse.estimate_log import EstimateLog
from graphfuse.metrics import chi2_band

NS = 1_000_000_000
MAX_POINTS = 1500          # per plotted line: enough for the eye, keeps the page small
COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]


def _plt():
    import matplotlib
    matplotlib.use("Agg")           # files only, never a display
    import matplotlib.pyplot as plt
    return plt


def _thin(n: int) -> np.ndarray:
    return np.arange(n) if n <= MAX_POINTS else np.linspace(0, n - 1, MAX_POINTS).astype(int)


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=72)     # fixed layout: tight bboxes cost more than the plotting
    _plt().close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _layout(fig) -> None:
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.94, wspace=0.18, hspace=0.45)


class JobData:
    """One job's saved results, loaded lazily."""

    def __init__(self, folder: Path, row: dict):
        self.folder, self.row = folder, row
        self.metrics = json.loads((folder / "metrics.json").read_text())
        self.start_ns = int(self.metrics.get("start_ns", 0))
        self.windows = self.metrics.get("fault_windows_s") or []
        self._log = self._series = None

    @property
    def ok(self) -> bool:
        return self.metrics.get("status") == "ok" and (self.folder / "log.npz").is_file() \
            and (self.folder / "series.npz").is_file()

    @property
    def log(self):
        if self._log is None:
            from graphfuse.estimate_log import EstimateLog
            self._log = EstimateLog.load(self.folder / "log.npz")
        return self._log

    @property
    def series(self) -> dict:
        if self._series is None:
            with np.load(self.folder / "series.npz", allow_pickle=False) as z:
                self._series = {k: z[k] for k in z.files}
        return self._series

    def ts(self, t_ns) -> np.ndarray:
        return (np.asarray(t_ns, np.int64) - self.start_ns) / NS


def _shade(ax, windows) -> None:
    for a, b in windows:
        if b > a:
            ax.axvspan(a, b, color="0.6", alpha=0.25, lw=0)
        else:                                   # an instant (a kidnap)
            ax.axvline(a, color="0.4", lw=1.2, ls="--")


def fig_trajectory(jobs: list[JobData]) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 5.0))
    s = jobs[0].series
    ax.plot(s["truth.pose"][:, 0], s["truth.pose"][:, 1], "k-", lw=2.2, alpha=0.5, label="truth")
    for i, j in enumerate(jobs):
        p = j.log.states.pose
        k = _thin(len(p))
        ax.plot(p[k, 0], p[k, 1], "-", color=COLORS[i % len(COLORS)], lw=1.2, label=j.row["estimator"])
        if j.log.smoothed is not None and len(j.log.smoothed):
            q = j.log.smoothed.pose
            k = _thin(len(q))
            ax.plot(q[k, 0], q[k, 1], "--", color=COLORS[i % len(COLORS)], lw=1.0,
                    label=f"{j.row['estimator']} (smoothed)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("trajectory (x-y) against truth")
    return _png(fig)


def fig_errors(jobs: list[JobData]) -> str:
    plt = _plt()
    fig, axes = plt.subplots(len(jobs), 3, figsize=(12, 2.3 * len(jobs) + 0.6), squeeze=False, sharex=True)
    names = ("x (m)", "y (m)", "yaw (deg)")
    for r, j in enumerate(jobs):
        s = j.series
        if "online.t" not in s:
            continue
        t = j.ts(s["online.t"])
        k = _thin(len(t))
        for c, (idx, name) in enumerate(zip((0, 1, 5), names)):
            scale = 180 / math.pi if idx == 5 else 1.0
            e, sg = s["online.err"][k, idx] * scale, s["online.sigma"][k, idx] * scale
            ax = axes[r, c]
            ax.fill_between(t[k], -3 * sg, 3 * sg, color=COLORS[r % len(COLORS)], alpha=0.2, lw=0, label="±3σ")
            ax.plot(t[k], e, color=COLORS[r % len(COLORS)], lw=1.0, label="error")
            ax.axhline(0, color="k", lw=0.5)
            _shade(ax, j.windows)
            ax.grid(alpha=0.3)
            ax.set_title(f"{j.row['estimator']}: {name} error", fontsize=9)
            if r == len(jobs) - 1:
                ax.set_xlabel("t (s)")
        axes[r, 0].legend(fontsize=7, loc="upper left")
    _layout(fig)
    return _png(fig)


def fig_consistency(jobs: list[JobData], confidence: float = 0.95) -> str:
    plt = _plt()
    fig, axes = plt.subplots(len(jobs), 2, figsize=(12, 2.4 * len(jobs) + 0.6), squeeze=False, sharex=True)
    lo3, hi3 = chi2_band(3, 1, confidence)
    for r, j in enumerate(jobs):
        s, ax = j.series, axes[r, 0]
        if "online.nees" in s:
            t, v = j.ts(s["online.t"]), s["online.nees"]
            k = _thin(len(t))
            ax.semilogy(t[k], np.clip(v[k], 1e-4, None), color=COLORS[r % len(COLORS)], lw=0.8, label="NEES")
            ax.axhspan(lo3, hi3, color="tab:green", alpha=0.15, lw=0, label=f"{confidence:.0%} χ²(3) band")
            ax.axhline(3.0, color="tab:green", lw=0.8, ls="--")
        _shade(ax, j.windows)
        ax.set_title(f"{j.row['estimator']}: NEES (x, y, yaw)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
        ax = axes[r, 1]
        inn = j.log.innovations
        if inn is not None and len(inn):
            for c, sensor in enumerate(sorted(set(inn.sensor.tolist()))):
                m = inn.sensor == sensor
                t, v, dim = j.ts(inn.t[m]), inn.nis[m], inn.dim[m]
                k = _thin(len(t))
                col = COLORS[(c + 3) % len(COLORS)]
                ax.semilogy(t[k], np.clip(v[k], 1e-4, None), ".", ms=1.5, color=col, label=f"{sensor} NIS")
                for d in np.unique(dim):
                    lo, hi = chi2_band(int(d), 1, confidence)
                    ax.axhline(lo, color=col, lw=0.8, ls="--")
                    ax.axhline(hi, color=col, lw=0.8, ls="--", label=f"{confidence:.0%} χ²({int(d)}) band")
        _shade(ax, j.windows)
        ax.set_title(f"{j.row['estimator']}: NIS per sensor", fontsize=9)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left", markerscale=4)
        if r == len(jobs) - 1:
            axes[r, 0].set_xlabel("t (s)")
            axes[r, 1].set_xlabel("t (s)")
    _layout(fig)
    return _png(fig)


def fig_innovations(jobs: list[JobData]) -> str | None:
    plt = _plt()
    sensors = sorted({s for j in jobs if j.log.innovations is not None for s in j.log.innovations.sensor.tolist()})
    if not sensors:
        return None
    fig, axes = plt.subplots(len(jobs), len(sensors), figsize=(6 * len(sensors), 2.4 * len(jobs) + 0.6),
                             squeeze=False, sharex=True)
    for r, j in enumerate(jobs):
        inn = j.log.innovations
        for c, sensor in enumerate(sensors):
            ax = axes[r, c]
            ax.set_title(f"{j.row['estimator']}: {sensor} innovations (±2√S)", fontsize=9)
            ax.grid(alpha=0.3)
            _shade(ax, j.windows)
            if inn is None or not np.any(inn.sensor == sensor):
                continue
            sub = inn.for_sensor(sensor)
            order = np.argsort(sub.t, kind="stable")
            t = j.ts(sub.t[order])
            names = str(sub.variables[order[0]]).split(",") if len(order) else []
            for q, name in enumerate(names[: sub.y.shape[1]]):
                y = sub.y[order, q]
                sd = np.sqrt(np.clip(sub.S[order, q, q], 0, None))
                if not np.any(np.abs(y[np.isfinite(y)]) > 1e-12):
                    continue        # rows forced to zero (e.g. two_d_mode): nothing to see
                k = _thin(len(t))
                col = COLORS[q % len(COLORS)]
                ax.fill_between(t[k], -2 * sd[k], 2 * sd[k], color=col, alpha=0.12, lw=0)
                ax.plot(t[k], y[k], ".", ms=1.5, color=col, label=name)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, loc="upper left", markerscale=4)
            if r == len(jobs) - 1:
                ax.set_xlabel("t (s)")
    _layout(fig)
    return _png(fig)


def fig_bias(jobs: list[JobData]) -> str | None:
    with_bias = [j for j in jobs if np.isfinite(j.log.states.bias[:, 5]).any()]
    s0 = jobs[0].series
    if not with_bias or "truth.gyro_bias" not in s0:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(12, 3.2))
    tt = jobs[0].ts(s0["truth.gyro_bias.t"])
    ax.plot(tt, 1000 * s0["truth.gyro_bias"][:, 2], "k-", lw=2, alpha=0.5, label="truth")
    for i, j in enumerate(jobs):
        if j not in with_bias:
            continue
        st = j.log.states
        t = j.ts(st.t)
        k = _thin(len(t))
        b = 1000 * st.bias[k, 5]
        sd = 1000 * np.sqrt(np.clip(st.bias_cov[k, 5, 5], 0, None))
        col = COLORS[i % len(COLORS)]
        ax.fill_between(t[k], b - 2 * sd, b + 2 * sd, color=col, alpha=0.2, lw=0)
        ax.plot(t[k], b, color=col, lw=1.0, label=f"{j.row['estimator']} (±2σ)")
    _shade(ax, jobs[0].windows)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("gyro z bias (mrad/s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("gyro-z bias estimate against truth")
    return _png(fig)


def fig_particle_cloud(jobs: list[JobData]) -> str | None:
    """Particle-cloud snapshots of a particle filter (log.meta["particle_cloud"]) over the true path: before,
    at and after each event window, and the last one, so re-localisation (or its absence) is visible."""
    pf_jobs = [j for j in jobs if (j.log.meta.get("particle_cloud") or {}).get("t")]
    if not pf_jobs:
        return None
    plt = _plt()
    j = pf_jobs[0]
    cloud = j.log.meta["particle_cloud"]
    t = j.ts(cloud["t"])
    marks = [t[0]]
    for a, b in j.windows:
        marks += [a - 1.0, b + 1.0, b + 5.0, b + 10.0]
    marks.append(t[-1])
    picks = sorted({int(np.argmin(np.abs(t - m))) for m in marks})
    fig, ax = plt.subplots(figsize=(6.5, 5.0))
    s = j.series
    ax.plot(s["truth.pose"][:, 0], s["truth.pose"][:, 1], "k-", lw=1.5, alpha=0.4, label="truth")
    cmap = plt.get_cmap("viridis")
    for n, i in enumerate(picks):
        poses = np.asarray(cloud["poses"][i], float).reshape(-1, 3)
        ax.scatter(poses[:, 0], poses[:, 1], s=4, color=cmap(n / max(len(picks) - 1, 1)),
                   label=f"t = {t[i]:.1f} s ({cloud['n'][i]} particles)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, markerscale=3)
    ax.set_title(f"{j.row['estimator']}: particle cloud snapshots")
    return _png(fig)


def fig_end_points(logs: dict[str, EstimateLog], title: str = "") -> bytes:
    """PNG bytes: each log's online (and smoothed) x-y trajectory, with its end point marked and labelled.
    For recordings without ground truth (a real bag), where estimators can only be compared with each other."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 5.0))
    for i, (name, log) in enumerate(logs.items()):
        c = COLORS[i % len(COLORS)]
        p = log.states.pose
        k = _thin(len(p))
        ax.plot(p[k, 0], p[k, 1], "-", color=c, lw=1.2, label=name)
        if log.smoothed is not None and len(log.smoothed):
            q = log.smoothed.pose
            ax.plot(q[_thin(len(q)), 0], q[_thin(len(q)), 1], "--", color=c, lw=1.0, label=f"{name} (smoothed)")
        ax.plot(p[-1, 0], p[-1, 1], "o", color=c, ms=7)
        ax.annotate(f"{name} end ({p[-1, 0]:.2f}, {p[-1, 1]:.2f})", (p[-1, 0], p[-1, 1]), fontsize=8,
                    xytext=(5, 5), textcoords="offset points", color=c)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "trajectories and end points")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()
