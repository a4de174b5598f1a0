"""The report's figures, each a function of one case's saved job results (JobData) returning a base64 PNG.

Plots only what the study saved: each job's log.npz (EstimateLog.load), series.npz (the evaluation's time series
and the truth at the same stamps) and metrics.json. Every `fig_*` has a `draw_*` twin that returns the matplotlib
Figure (or None when there is nothing to draw), so tests can inspect the panels; `fig_*` renders it to a small PNG.

Conventions, for every figure: small multiples (one panel per estimator, or per estimator and sensor), a panel is
created only when it has data to show (no empty axes), legends sit outside the data (one figure legend above the
panels), fault windows are shaded on every time axis. A fixed layout (`layout.Panels`) places the panels: margins and
gaps in points from STYLE's font sizes and the texts there are (tick label strings measured, not a layout pass
over every artist, which was most of the drawing time); panels sharing one time range show its tick labels only
on the bottom panel of each column. Ticks are few and only inside the view (each is a costly artist).
Size: lines are thinned to MAX_POINTS (keeping the largest excursions of scattered points), the PNG is drawn at
DPI and quantised to a PALETTE-colour palette, which keeps a full default-study page under 5 MB.
"""
from __future__ import annotations

import base64
import functools
import gc
import io
import json
import math
import textwrap
from pathlib import Path

import numpy as np

from graphfuse.estimate_log import EstimateLog
from graphfuse.metrics import chi2_band
from graphfuse.report.layout import DPI, Panels, colorbar_beside, few_ticks, measurer, same_x

NS = 1_000_000_000
MAX_POINTS = 1500          # per plotted line: enough for the eye, keeps the page small
MAX_DOTS = 800             # per scattered series (innovations, NIS), plus its largest excursions
MIN_UPDATES = 20           # a sensor with fewer innovations is named under the figure, not given panels
PALETTE = 64               # colours in the quantised PNG (FASTOCTREE keeps thin lines true to colour); the
PALETTE_GRADIENT = 128     # trajectory figure's colour scale needs more
COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
          "tab:cyan", "tab:gray"]
WIDTH = 12.0               # inches: every case figure is this wide (the page is ~1400 px)
STYLE = {"font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "xtick.labelsize": 7, "ytick.labelsize": 7,
         "legend.fontsize": 7, "axes.titlelocation": "left", "lines.linewidth": 1.0, "axes.grid": True,
         "grid.alpha": 0.3, "figure.constrained_layout.h_pad": 0.03, "figure.constrained_layout.w_pad": 0.03,
         # titles at the top of their panel: no panel has top ticks or a top label, so matplotlib's automatic
         # title placement (which measures every axis's tick labels at each layout pass and draw, a quarter of a
         # case's drawing time) finds the same place; the images are the same, byte for byte
         "axes.titley": 1.0}
WINDOW = {"color": "0.6", "alpha": 0.25}


def _plt():
    import matplotlib
    matplotlib.use("Agg")           # files only, never a display
    import matplotlib.pyplot as plt
    return plt


def _thin(n: int, limit: int | None = None) -> np.ndarray:
    limit = limit or MAX_POINTS
    return np.arange(n) if n <= limit else np.linspace(0, n - 1, limit).astype(int)


def _thin_keep(score: np.ndarray, limit: int | None = None) -> np.ndarray:
    """Indices of `limit` (MAX_DOTS) evenly spaced samples plus the limit/10 largest scores (outliers stay
    visible)."""
    limit = limit or MAX_DOTS
    n = len(score)
    if n <= limit:
        return np.arange(n)
    s = np.where(np.isfinite(score), score, -np.inf)
    top = np.argpartition(s, n - limit // 10)[n - limit // 10:]
    return np.unique(np.concatenate([_thin(n, limit), top]))


def _figure(w: float, h: float, layout: str | None = None):
    """A figure w x h inches drawn at DPI (one point is one pixel); its panels are placed by `Panels.arrange`
    (`layout` only for a figure outside the report)."""
    plt = _plt()
    return plt.figure(figsize=(w, h), dpi=DPI, layout=layout, facecolor="white")


def _share_mathtext(fig) -> None:
    """Give the figure's Agg renderer the process's one mathtext parser: each renderer (one per figure) has its
    own, whose cache starts empty, and parsing a log axis's tick label (10$^{-3}$) takes ~70 ms."""
    r = fig.canvas.get_renderer()
    if hasattr(r, "mathtext_parser"):
        r.mathtext_parser = measurer().mathtext_parser


def png_bytes(fig, colors: int | None = None) -> bytes:
    """The figure as PNG bytes: drawn at DPI, quantised to a `colors` (PALETTE) colour palette, no dithering.
    Drawn once on the Agg canvas and quantised from its pixels (the same pixels savefig would encode)."""
    from PIL import Image
    with _plt().rc_context(STYLE):
        if fig.dpi != DPI:
            fig.set_dpi(DPI)
        _share_mathtext(fig)
        fig.canvas.draw()
        im = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB")
    _plt().close(fig)
    q = im.quantize(colors=colors or PALETTE, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    out = io.BytesIO()
    q.save(out, format="PNG", compress_level=8)     # 9 takes 2.5x the time for 1 % less
    return out.getvalue()


def _one_collection(f):
    """Run a figure function with Python's cyclic garbage collector paused, then collect the young generations
    once: a figure is some 10^5 objects in reference cycles, which the collector would otherwise scan several
    times while they are alive (a fifth of the report's time); once the figure is closed they are garbage."""
    @functools.wraps(f)
    def run(*args, **kwargs):
        was = gc.isenabled()
        gc.disable()
        try:
            return f(*args, **kwargs)
        finally:
            if was:
                gc.enable()
            gc.collect(1)
    return run


def _png(fig, colors: int | None = None) -> str | None:
    return None if fig is None else base64.b64encode(png_bytes(fig, colors)).decode()


class JobData:
    """One job's saved results, loaded lazily."""

    def __init__(self, folder: Path, row: dict):
        self.folder, self.row = folder, row
        self.metrics = json.loads((folder / "metrics.json").read_text())
        self.start_ns = int(self.metrics.get("start_ns", 0))
        self.windows = self.metrics.get("fault_windows_s") or []
        self._log = self._series = None

    @property
    def name(self) -> str:
        return str(self.row["estimator"])

    @property
    def ok(self) -> bool:
        return self.metrics.get("status") == "ok" and (self.folder / "log.npz").is_file() \
            and (self.folder / "series.npz").is_file()

    @property
    def log(self):
        if self._log is None:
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
            ax.axvspan(a, b, lw=0, **WINDOW)
        else:                                   # an instant (a kidnap)
            ax.axvline(a, color="0.4", lw=1.2, ls="--")


def _window_handles(jobs) -> list:
    from matplotlib.patches import Patch
    return [Patch(label="fault window", **WINDOW)] if any(j.windows for j in jobs) else []


def _top_legend(fig, handles: list) -> None:
    """One figure legend, centred above the panels (`Panels.arrange` keeps its height free)."""
    if handles:
        fig.legend(handles=handles, loc="upper center", ncols=len(handles), frameon=False)


def _grid(n: int, ncols: int) -> tuple[int, int]:
    ncols = max(1, min(ncols, n))
    return math.ceil(n / ncols), ncols


def _f(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


# ---------------------------------------------------------------- trajectories

def _position_error(j: JobData):
    """(t s, |online x-y error| m) from the evaluation's series, or None."""
    s = j.series
    if "online.err" not in s or not len(s["online.t"]):
        return None
    e = _f(s["online.err"])
    return j.ts(s["online.t"]), np.hypot(e[:, 0], e[:, 1])


def _finite_xy(table) -> tuple[np.ndarray, np.ndarray]:
    p = _f(table.pose)[:, :2]
    m = np.isfinite(p).all(axis=1)
    return np.flatnonzero(m), p[m]


def draw_trajectory(jobs: list[JobData], ncols: int = 3):
    """Small multiples: one x-y panel per estimator, the truth in each, the online trajectory coloured by its
    position error (one log colour scale and colourbar for the case), the smoothed one dashed when present."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm
    from matplotlib.lines import Line2D
    plt = _plt()
    jobs = [j for j in jobs if len(j.log.states)]
    if not jobs:
        return None
    errs = {j.name: _position_error(j) for j in jobs}
    allerr = np.concatenate([e[1][np.isfinite(e[1])] for e in errs.values() if e is not None] or [np.zeros(0)])
    vmin = max(float(np.percentile(allerr, 2)) if allerr.size else 0.01, 1e-3)
    vmax = max(float(allerr.max()) if allerr.size else 1.0, vmin * 10)
    norm, cmap = LogNorm(vmin, vmax), plt.get_cmap("turbo")
    nrows, ncols = _grid(len(jobs), ncols)
    panel_w = (WIDTH - 0.8) / ncols                 # 0.8 in for the colourbar
    tp = _f(jobs[0].series["truth.pose"])[:, :2]
    tp = tp[np.isfinite(tp).all(axis=1)]
    span = np.ptp(tp, axis=0) if len(tp) else np.ones(2)
    aspect = float(np.clip((span[1] + 0.3 * span.max()) / max(span[0] + 0.3 * span.max(), 1e-9), 0.45, 1.1))
    with plt.rc_context(STYLE):
        fig = _figure(WIDTH, (panel_w * aspect + 0.45) * nrows + 0.35)
        panels = Panels(fig, nrows, ncols)
        for i, j in enumerate(jobs):
            ax = panels.add(i // ncols, i % ncols)
            few_ticks(ax, 6, 5, xsteps=(1, 2, 2.5, 5, 10))
            truth = _f(j.series["truth.pose"])[:, :2]
            truth = truth[np.isfinite(truth).all(axis=1)]
            ax.plot(truth[:, 0], truth[:, 1], "-", color="0.55", lw=3.0, alpha=0.5, zorder=1)
            idx, p = _finite_xy(j.log.states)
            k = _thin(len(p))
            p = p[k]
            view = [p]
            title = j.name
            if errs[j.name] is not None and len(p) > 1:
                te, ee = errs[j.name]
                t = j.ts(j.log.states.t)[idx][k]
                e = np.interp(t, te, np.nan_to_num(ee, nan=vmax))
                lc = LineCollection(np.stack([p[:-1], p[1:]], axis=1), cmap=cmap, norm=norm, lw=1.4, zorder=3)
                lc.set_array(np.clip(0.5 * (e[:-1] + e[1:]), vmin, vmax))
                ax.add_collection(lc, autolim=True)
                fin = ee[np.isfinite(ee)]
                if fin.size:
                    title += f"   x-y RMSE {math.sqrt(float(np.mean(fin ** 2))):.2f} m, max {fin.max():.2f} m"
            elif len(p):
                ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=1.2, zorder=3)
            sm = j.log.smoothed
            if sm is not None and len(sm):
                _, q = _finite_xy(sm)
                q = q[_thin(len(q))]
                ax.plot(q[:, 0], q[:, 1], "--", color="k", lw=0.8, alpha=0.7, zorder=2)
                view.append(q)
            _clip_view(ax, truth, np.concatenate(view))
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(title)
            if i // ncols == nrows - 1 or i + ncols >= len(jobs):
                ax.set_xlabel("x (m)")
            if i % ncols == 0:
                ax.set_ylabel("y (m)")
        cax = fig.add_axes((0.0, 0.0, 1.0, 1.0), label="<colorbar>")
        fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax, label="online position error (m)")
        handles = [Line2D([], [], color="0.55", lw=3, alpha=0.5, label="truth"),
                   Line2D([], [], color=cmap(0.25), lw=1.4, label="online (colour: position error)")]
        if any(j.log.smoothed is not None and len(j.log.smoothed) for j in jobs):
            handles.append(Line2D([], [], color="k", ls="--", lw=0.8, alpha=0.7, label="smoothed"))
        _top_legend(fig, handles)
        colorbar_beside(panels, cax, shrink=min(0.9, 0.45 * nrows), inner_x=True)
    return fig


def _clip_view(ax, truth: np.ndarray, est: np.ndarray) -> None:
    """Limits covering truth and estimate, but never more than 1.5 truth extents beyond the truth: an estimate
    that runs away is clipped, with a note, rather than shrinking the truth to a dot."""
    if not len(truth):
        return
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    ext = max(float((hi - lo).max()), 2.0)
    cap_lo, cap_hi = lo - 1.5 * ext, hi + 1.5 * ext
    if len(est):
        elo, ehi = est.min(axis=0), est.max(axis=0)
        lo, hi = np.minimum(lo, elo), np.maximum(hi, ehi)
    clipped = bool(np.any(lo < cap_lo) or np.any(hi > cap_hi))
    lo, hi = np.maximum(lo, cap_lo), np.minimum(hi, cap_hi)
    ax.ignore_existing_data_limits = True       # the view: these bounds, widened to the panel by the aspect
    ax.update_datalim(np.array([lo, hi]))
    ax.margins(0.04)
    ax.autoscale_view()
    if clipped:
        ax.text(0.01, 0.01, "estimate leaves the view", transform=ax.transAxes, fontsize=7, color="tab:red",
                va="bottom", ha="left", bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 1})


@_one_collection
def fig_trajectory(jobs: list[JobData]) -> str | None:
    return _png(draw_trajectory(jobs), PALETTE_GRADIENT)


# ---------------------------------------------------------------- errors and NEES

def draw_errors(jobs: list[JobData], confidence: float = 0.95):
    """One row per estimator: x, y and yaw error against time with the ±3σ band, and the NEES on (x, y, yaw)
    with its per-sample χ²(3) band (log scale)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    plt = _plt()
    jobs = [j for j in jobs if "online.t" in j.series and len(j.series["online.t"])]
    if not jobs:
        return None
    lo3, hi3 = chi2_band(3, 1, confidence)
    names = ("x error (m)", "y error (m)", "yaw error (deg)", "NEES on (x, y, yaw)")
    with plt.rc_context(STYLE):
        fig = _figure(WIDTH, 1.2 * len(jobs) + 0.5)
        panels = Panels(fig, len(jobs), 4)
        for r, j in enumerate(jobs):
            s, col = j.series, COLORS[r % len(COLORS)]
            t = j.ts(s["online.t"])
            k = _thin(len(t))
            for c in range(4):
                ax = panels.add(r, c)
                if c < 3:
                    idx = (0, 1, 5)[c]
                    scale = 180 / math.pi if idx == 5 else 1.0
                    e, sg = _f(s["online.err"])[k, idx] * scale, _f(s["online.sigma"])[k, idx] * scale
                    ax.fill_between(t[k], -3 * sg, 3 * sg, color=col, alpha=0.2, lw=0)
                    ax.plot(t[k], e, color=col, lw=0.9)
                    ax.axhline(0, color="k", lw=0.5)
                elif "online.nees" in s:
                    v = _f(s["online.nees"])[k]
                    ax.set_yscale("log")
                    ax.axhspan(lo3, hi3, color="tab:green", alpha=0.15, lw=0)
                    ax.axhline(3.0, color="tab:green", lw=0.8, ls="--")
                    ax.plot(t[k], np.clip(v, 1e-4, None), color=col, lw=0.8)
                _shade(ax, j.windows)
                ax.set_title(f"{j.name}: {names[c]}" if c == 0 else names[c])
                if r == len(jobs) - 1:
                    ax.set_xlabel("t (s)")
        same_x(fig)
        handles = [Line2D([], [], color="0.3", label="online error"),
                   Patch(color="0.3", alpha=0.2, lw=0, label="±3σ"),
                   Patch(color="tab:green", alpha=0.15, lw=0, label=f"NEES {confidence:.0%} χ²(3) band, 3 dashed")]
        _top_legend(fig, handles + _window_handles(jobs))
        panels.arrange()
    return fig


@_one_collection
def fig_errors(jobs: list[JobData]) -> str | None:
    return _png(draw_errors(jobs))


# ---------------------------------------------------------------- innovations and NIS

def _innovation_panels(j: JobData) -> list[dict]:
    """Per sensor the estimator fused: the innovation variables with data (rows forced to zero, e.g. by
    two_d_mode, are skipped) and the finite NIS; a sensor with neither gives nothing."""
    inn = j.log.innovations
    if inn is None or not len(inn):
        return []
    out = []
    for sensor in sorted(set(inn.sensor.tolist())):
        sub = inn.for_sensor(sensor)
        order = np.argsort(sub.t, kind="stable")
        t = j.ts(sub.t[order])
        y, S = _f(sub.y)[order], _f(sub.S)[order]
        names = str(sub.variables[order[0]]).split(",") if len(order) else []
        lines = []
        for q, name in enumerate(names[: y.shape[1]]):
            yq = y[:, q]
            fin = np.isfinite(yq)
            if not np.any(np.abs(yq[fin]) > 1e-12):
                continue            # rows forced to zero (e.g. two_d_mode): nothing to see
            sd = np.sqrt(np.clip(S[:, q, q], 0, None))
            lines.append((name, yq, sd))
        nis = _f(sub.nis)[order]
        nis_ok = np.isfinite(nis)
        acc = np.asarray(sub.accepted, bool)[order]
        if lines or nis_ok.any():
            out.append({"sensor": sensor, "n": len(t), "t": t, "lines": lines, "nis": nis, "accepted": acc,
                        "dims": sorted({int(d) for d in np.asarray(sub.dim)[order][nis_ok]})})
    return out


def _innovation_ylim(ax, lines) -> None:
    """Symmetric y-limits set by the innovations (their 99.5th percentile magnitude), showing the ±2√S band
    only up to three times that: a band far wider than the innovations would flatten them to a line."""
    mags = [np.abs(y[np.isfinite(y)]) for _, y, _ in lines]
    big = max((float(np.percentile(m, 99.5)) for m in mags if m.size), default=0.0)
    bands = [2 * sd[np.isfinite(sd)] for _, _, sd in lines]
    band = max((float(np.median(b)) for b in bands if b.size), default=0.0)
    lim = 1.15 * max(big, min(band, 3 * big))
    if lim > 0 and np.isfinite(lim):
        ax.set_ylim(-lim, lim)


def draw_innovations(jobs: list[JobData], confidence: float = 0.95, pairs_per_row: int = 2):
    """One pair of panels per (estimator, sensor it fused): the innovations with ±2√S, and the NIS with its
    per-sample χ² band (rejected measurements marked). Estimators without innovations get no panels."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    plt = _plt()
    items = [(r, j, p) for r, j in enumerate(jobs) for p in _innovation_panels(j)]
    few = [f"{j.name} · {p['sensor']} ({p['n']})" for _, j, p in items if p["n"] < MIN_UPDATES]
    items = [it for it in items if it[2]["n"] >= MIN_UPDATES]
    if not items:
        return None
    nrows, per = _grid(len(items), pairs_per_row)
    any_rejected = False
    with plt.rc_context(STYLE):
        fig = _figure(WIDTH, 1.45 * nrows + 0.6)
        panels = Panels(fig, nrows, 2 * per, width_ratios=[1.6, 1.0] * per)
        for n, (r, j, p) in enumerate(items):
            row, c0 = n // per, 2 * (n % per)
            t = p["t"]
            last = n + per >= len(items)
            if p["lines"]:
                ax = panels.add(row, c0)
                for q, (name, y, sd) in enumerate(p["lines"]):
                    k = _thin_keep(np.abs(y) / np.where(sd > 0, sd, 1.0))
                    col = COLORS[q % len(COLORS)]
                    kk = _thin(len(t))
                    ax.fill_between(t[kk], -2 * sd[kk], 2 * sd[kk], color=col, alpha=0.12, lw=0)
                    ax.plot(t[k], y[k], ".", ms=1.5, color=col)
                _shade(ax, j.windows)
                _innovation_ylim(ax, p["lines"])
                ax.set_title(f"{j.name} · {p['sensor']}: innovation")
                panels.names_beside(ax, c0, [(name, COLORS[q % len(COLORS)]) for q, (name, _, _) in
                                             enumerate(p["lines"])])
                if last:
                    ax.set_xlabel("t (s)")
            ok = np.isfinite(p["nis"])
            if ok.any():
                ax = panels.add(row, c0 + 1)
                ax.set_yscale("log")
                for d in p["dims"]:
                    lo, hi = chi2_band(d, 1, confidence)
                    ax.axhspan(lo, hi, color="tab:green", alpha=0.15, lw=0)
                v, acc, tt = p["nis"][ok], p["accepted"][ok], t[ok]
                k = _thin_keep(v)
                col = COLORS[r % len(COLORS)]
                a, rej = k[acc[k]], k[~acc[k]]
                ax.plot(tt[a], np.clip(v[a], 1e-4, None), ".", ms=1.5, color=col)
                if len(rej):
                    any_rejected = True
                    ax.plot(tt[rej], np.clip(v[rej], 1e-4, None), "x", ms=3, color="tab:red")
                _shade(ax, j.windows)
                ax.set_title(f"NIS ({len(v)} updates)" if p["lines"] else f"{j.name} · {p['sensor']}: NIS")
                if last:
                    ax.set_xlabel("t (s)")
        same_x(fig)
        handles = [Patch(color="0.3", alpha=0.12, lw=0, label="±2√S"),
                   Patch(color="tab:green", alpha=0.15, lw=0, label=f"NIS {confidence:.0%} χ²(dim) band")]
        if any_rejected:
            handles.append(Line2D([], [], ls="", marker="x", color="tab:red", label="rejected"))
        _top_legend(fig, handles + _window_handles(jobs))
        note = None
        if few:
            note = fig.supxlabel(textwrap.fill(f"not plotted, fewer than {MIN_UPDATES} innovations: " + ", ".join(few),
                                               170), fontsize=7, color="0.3")
        panels.arrange(note=note)
    return fig


@_one_collection
def fig_innovations(jobs: list[JobData]) -> str | None:
    return _png(draw_innovations(jobs))


# ---------------------------------------------------------------- gyro bias

def bias_window(truth: np.ndarray, est: np.ndarray, sd: np.ndarray) -> tuple[float, float, float]:
    """y-limits (lo, hi) for a bias panel and the settled sigma they were sized by, all in the inputs' unit.

    The window is the truth's range ± 4 settled sigma (the median sigma over the last half of the run, floored
    at 2 % of the truth's size), widened to show the estimate's transient (its 0.5-99.5 percentile range) but
    never beyond the truth's range ± max(8 settled sigma, twice the truth's size, 2 mrad/s), which still shows
    an estimate of the wrong sign (a flipped IMU): an estimate that runs away is clipped (the caller marks
    where it leaves)."""
    truth, est, sd = _f(truth), _f(est), _f(sd)
    truth, e = truth[np.isfinite(truth)], est[np.isfinite(est)]
    tlo, thi = (float(truth.min()), float(truth.max())) if truth.size else (0.0, 0.0)
    size = max(abs(tlo), abs(thi))
    late = sd[len(sd) // 2:]
    late = late[np.isfinite(late)]
    settled = max(float(np.median(late)) if late.size else 1.0, 0.02 * size, 1e-3)
    lo, hi = tlo - 4 * settled, thi + 4 * settled
    reach = max(8 * settled, 2 * size, 2.0)
    if e.size:
        elo, ehi = np.percentile(e, [0.5, 99.5])
        lo = min(lo, max(float(elo), tlo - reach))
        hi = max(hi, min(float(ehi), thi + reach))
    pad = 0.05 * (hi - lo)
    return lo - pad, hi + pad, settled


def _bias_jobs(jobs: list[JobData]) -> list[JobData]:
    return [j for j in jobs if len(j.log.states) and np.isfinite(_f(j.log.states.bias[:, 5])).any()
            and "truth.gyro_bias" in j.series]


def draw_bias(jobs: list[JobData], ncols: int = 3):
    """One panel per estimator with a bias state: its gyro-z bias estimate (mrad/s) with ±2σ, the smoothed
    estimate dashed when there is one, and the truth; y zoomed by `bias_window`, an estimate leaving the window
    marked with an arrow and its extreme value."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    plt = _plt()
    bj = _bias_jobs(jobs)
    if not bj:
        return None
    nrows, ncols = _grid(len(bj), ncols)
    with plt.rc_context(STYLE):
        fig = _figure(WIDTH, 2.2 * nrows + 0.5)
        panels = Panels(fig, nrows, ncols)
        smoothed_any = False
        for i, j in enumerate(bj):
            ax = panels.add(i // ncols, i % ncols)
            col = COLORS[jobs.index(j) % len(COLORS)]
            s, st = j.series, j.log.states
            tt, truth = j.ts(s["truth.gyro_bias.t"]), 1000 * _f(s["truth.gyro_bias"])[:, 2]
            t = j.ts(st.t)
            b = 1000 * _f(st.bias[:, 5])
            sd = 1000 * np.sqrt(np.clip(_f(st.bias_cov[:, 5, 5]), 0, None))
            ok = np.isfinite(b)
            t, b, sd = t[ok], b[ok], sd[ok]
            lo, hi, settled = bias_window(truth, b, sd)
            k = _thin(len(t))
            ax.fill_between(t[k], b[k] - 2 * sd[k], b[k] + 2 * sd[k], color=col, alpha=0.2, lw=0)
            ax.plot(tt[_thin(len(tt))], truth[_thin(len(tt))], "k-", lw=1.6, alpha=0.7, zorder=4)
            ax.plot(t[k], b[k], color=col, lw=1.1, zorder=5)
            sm = j.log.smoothed
            if sm is not None and len(sm) and np.isfinite(_f(sm.bias[:, 5])).any():
                smoothed_any = True
                q = _thin(len(sm))
                ax.plot(j.ts(sm.t)[q], 1000 * _f(sm.bias[q, 5]), "--", color=col, lw=1.0, zorder=5)
            ax.set_ylim(lo, hi)
            _mark_leaving(ax, t, b, lo, hi)
            _shade(ax, j.windows)
            ax.set_title(f"{j.name}: end {b[-1]:.1f} ± {2 * sd[-1]:.1f} (2σ), truth {truth[-1]:.1f}" if len(b)
                         else j.name)
            if i % ncols == 0:
                ax.set_ylabel("gyro z bias (mrad/s)")
            if i + ncols >= len(bj):
                ax.set_xlabel("t (s)")
        same_x(fig)
        handles = [Line2D([], [], color="k", lw=1.6, alpha=0.7, label="truth"),
                   Line2D([], [], color="0.3", lw=1.1, label="online estimate"),
                   Patch(color="0.3", alpha=0.2, lw=0, label="±2σ")]
        if smoothed_any:
            handles.append(Line2D([], [], color="0.3", ls="--", label="smoothed"))
        _top_legend(fig, handles + _window_handles(jobs))
        panels.arrange()
    return fig


def _excursion_start(out: np.ndarray) -> int:
    """Where the main excursion outside the window starts: the one the estimate ends in, else the longest."""
    d = np.diff(np.concatenate([[0], out.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    k = len(starts) - 1 if out[-1] else int(np.argmax(ends - starts))
    return int(starts[k])


def _mark_leaving(ax, t: np.ndarray, b: np.ndarray, lo: float, hi: float) -> None:
    """Where the estimate leaves the y-window (its main excursion): an arrow at the edge, and, unless the
    excursion is brief, when it leaves and the extreme value it reaches."""
    notes, far = [], False
    for side, out, edge, extreme in (("below", b < lo, lo, b.min() if len(b) else 0.0),
                                     ("above", b > hi, hi, b.max() if len(b) else 0.0)):
        if not out.any():
            continue
        i = _excursion_start(out)
        inside = edge + (0.12 if side == "below" else -0.12) * (hi - lo)
        ax.annotate("", xy=(t[i], edge), xytext=(t[i], inside), zorder=6, annotation_clip=False,
                    arrowprops={"arrowstyle": "-|>", "color": "tab:red", "lw": 1.2})
        notes.append(f"leaves {side} at {t[i]:.0f} s, reaches {extreme:.0f}")
        far = far or out.mean() > 0.02 or bool(out[-1])
    if far:                     # a brief excursion (the start-up transient) gets the arrow only
        ax.text(0.99, 0.03 if b[-1] > hi else 0.97, "estimate " + "; ".join(notes), transform=ax.transAxes,
                fontsize=7, color="tab:red", ha="right", va="bottom" if b[-1] > hi else "top", zorder=7,
                bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 1})


@_one_collection
def fig_bias(jobs: list[JobData]) -> str | None:
    return _png(draw_bias(jobs))


# ---------------------------------------------------------------- particle cloud

def draw_particle_cloud(jobs: list[JobData]):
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
    with plt.rc_context(STYLE):
        fig = _figure(7.5, 4.6)
        panels = Panels(fig, 1, 1)
        ax = panels.add(0, 0)
        s = j.series
        ax.plot(_f(s["truth.pose"])[:, 0], _f(s["truth.pose"])[:, 1], "k-", lw=1.5, alpha=0.4, label="truth")
        cmap = plt.get_cmap("viridis")
        for n, i in enumerate(picks):
            poses = np.asarray(cloud["poses"][i], float).reshape(-1, 3)
            ax.scatter(poses[:, 0], poses[:, 1], s=3, color=cmap(n / max(len(picks) - 1, 1)),
                       label=f"t = {t[i]:.1f} s ({cloud['n'][i]} particles)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{j.name}: particle cloud snapshots")
        panels.arrange(side_legend=fig.legend(loc="upper right", markerscale=3, frameon=False))
    return fig


@_one_collection
def fig_particle_cloud(jobs: list[JobData]) -> str | None:
    return _png(draw_particle_cloud(jobs))


def fig_end_points(logs: dict[str, EstimateLog], title: str = "") -> bytes:
    """PNG bytes: each log's online (and smoothed) x-y trajectory, with its end point marked and labelled.
    For recordings without ground truth (a real bag), where estimators can only be compared with each other."""
    plt = _plt()
    with plt.rc_context(STYLE):
        fig = _figure(8.0, 5.5, layout="constrained")
        ax = fig.add_subplot()
        for i, (name, log) in enumerate(logs.items()):
            c = COLORS[i % len(COLORS)]
            p = _f(log.states.pose)
            k = _thin(len(p))
            ax.plot(p[k, 0], p[k, 1], "-", color=c, lw=1.2, label=name)
            if log.smoothed is not None and len(log.smoothed):
                q = _f(log.smoothed.pose)
                ax.plot(q[_thin(len(q)), 0], q[_thin(len(q)), 1], "--", color=c, lw=1.0, label=f"{name} (smoothed)")
            ax.plot(p[-1, 0], p[-1, 1], "o", color=c, ms=7)
            ax.annotate(f"{name} end ({p[-1, 0]:.2f}, {p[-1, 1]:.2f})", (p[-1, 0], p[-1, 1]), fontsize=8,
                        xytext=(5, 5), textcoords="offset points", color=c, zorder=10,
                        bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 1})
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        fig.legend(loc="outside right upper", frameon=False)
        ax.set_title(title or "trajectories and end points")
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=80, facecolor="white")
    plt.close(fig)
    return buf.getvalue()
