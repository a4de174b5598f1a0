"""The report's fixed layout: panels in a grid at places computed in points (one point is one pixel at DPI) from
the fonts and the texts there are, instead of matplotlib's constrained layout, whose pass over every artist's
extent was most of a figure's drawing time; and tick locators that give few ticks, only inside the view (a tick
is the dearest artist to draw). Used by every report figure (figures.py, navigation.py, recordings.py)."""
from __future__ import annotations

import functools

import numpy as np

DPI = 72                   # the report's figures are drawn at this: one point is one pixel

GAP = 10.0                 # points between neighbouring panels' texts, and at the figure's edges: EDGE
EDGE = 4.0


@functools.lru_cache(maxsize=1)
def measurer():
    from matplotlib.backends.backend_agg import RendererAgg
    return RendererAgg(1, 1, DPI)         # measures texts; its mathtext parser (and cache) is lent to every figure


@functools.lru_cache(maxsize=8192)
def text_wh(s: str, size: float) -> tuple[float, float]:
    """Width and height (points) of a one-line text at `size` points as Agg lays it out at DPI: at least the
    height of "lp", like matplotlib's own text boxes; mathtext (log tick labels) measured as such."""
    from matplotlib import cbook
    from matplotlib.font_manager import FontProperties
    r, prop = measurer(), FontProperties(size=size)
    w, h, _ = r.get_text_width_height_descent(s, prop, bool(cbook.is_math_text(s)))
    return float(w), float(max(h, r.get_text_width_height_descent("lp", prop, False)[1]))


def tick_strings(axis, minor: bool = False) -> list[str]:
    """The labels of the major (minor) ticks the axis will draw (those inside its view)."""
    locs = np.asarray(axis.get_minorticklocs() if minor else axis.get_majorticklocs(), float)
    if not len(locs):
        return []
    lo, hi = sorted(axis.get_view_interval())
    tol = 1e-9 * max(abs(hi - lo), abs(hi), abs(lo), 1e-300)
    labels = (axis.get_minor_formatter() if minor else axis.get_major_formatter()).format_ticks(locs)
    return [s for v, s in zip(locs, labels) if lo - tol <= v <= hi + tol and s]


class _InView:
    """A tick locator returning only the ticks inside the view: matplotlib makes a tick object (two marks, a
    grid line and two labels, the drawing's dearest part) for every location a locator returns, drawn or not."""

    def tick_values(self, vmin, vmax):
        locs = np.asarray(super().tick_values(vmin, vmax))
        lo, hi = min(vmin, vmax), max(vmin, vmax)
        tol = 1e-9 * max(hi - lo, abs(hi), abs(lo), 1e-300)
        return locs[(locs >= lo - tol) & (locs <= hi + tol)]


@functools.lru_cache(maxsize=1)
def _in_view_locators() -> tuple[type, type]:
    from matplotlib.ticker import LogLocator, MaxNLocator

    class InViewMaxN(_InView, MaxNLocator):
        pass

    class InViewLog(_InView, LogLocator):
        pass
    return InViewMaxN, InViewLog


def locator(n: int, log: bool = False, steps=(1, 2, 2.5, 5, 10)):
    """At most n + 1 ticks at round steps (a log axis: n decades), inside the view."""
    maxn, logl = _in_view_locators()
    return logl(numticks=n) if log else maxn(n, steps=list(steps))


def few_ticks(ax, nx: int = 5, ny: int = 4, xsteps=(1, 2, 2.5, 3, 5, 10)) -> None:
    """At most nx + 1 and ny + 1 labelled ticks (inside the view, round steps: on x also 3, so a 140 s run gets
    0, 30, ..., 120 rather than 0, 50, 100) and no minor ticks: enough to read, and ticks are most of the drawing's
    time."""
    from matplotlib.ticker import NullLocator
    for axis, n, steps in ((ax.xaxis, nx, xsteps), (ax.yaxis, ny, (1, 2, 2.5, 5, 10))):
        log = axis.get_scale() == "log"
        axis.set_major_locator(locator(n + 1 if log else n, log, steps))
        axis.set_minor_locator(NullLocator())


def same_x(fig) -> None:
    """One time range on every panel (set, not shared), and few ticks on each."""
    axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    for ax in axes:
        few_ticks(ax)
    lo = min((ax.dataLim.x0 for ax in axes if np.isfinite(ax.dataLim.x0)), default=None)
    hi = max((ax.dataLim.x1 for ax in axes if np.isfinite(ax.dataLim.x1)), default=None)
    if lo is not None and hi is not None and hi > lo:
        pad = 0.02 * (hi - lo)
        for ax in axes:
            ax.set_xlim(lo - pad, hi + pad)


class Panels:
    """Panels in a grid at fixed places: the margins and gaps are sized in points (one point is one pixel at
    DPI) from the fonts in STYLE and the texts that are there: tick labels (their strings measured, no layout
    pass over the artists), axis labels, titles, legends beside a panel, the figure legend above and a note
    below. Panels of a column have one width, rows one height; axis labels sit at a fixed distance from their
    panel (aligned along a row or column)."""

    def __init__(self, fig, nrows: int, ncols: int, width_ratios=None):
        self.fig, self.nrows, self.ncols = fig, nrows, ncols
        self.ratios = np.asarray(width_ratios or [1.0] * ncols, float)
        self.cells: dict[tuple[int, int], object] = {}
        self.beside: dict[int, float] = {}         # column -> points its panels' legends need on their right

    def add(self, r: int, c: int, **kw):
        ax = self.fig.add_axes((0.0, 0.0, 1.0, 1.0), **kw)
        self.cells[r, c] = ax
        return ax

    def names_beside(self, ax, c: int, names: list[tuple[str, str]], size: float = 6.0) -> None:
        """A legend of (name, colour) pairs outside the panel's right edge from its top, each "● name" in its
        colour: a text each, a fraction of a legend's drawing time."""
        from matplotlib.transforms import ScaledTranslation
        w = 0.0
        for i, (name, color) in enumerate(names):
            s = f"● {name}"
            at = ax.transAxes + ScaledTranslation(2 / 72, -i * 1.3 * size / 72, self.fig.dpi_scale_trans)
            ax.text(1.0, 1.0, s, transform=at, fontsize=size, color=color, va="top", ha="left")
            w = max(w, 2 + text_wh(s, size)[0])
        self.beside[c] = max(self.beside.get(c, 0.0), w)

    def arrange(self, inner_x: bool = False, right: float = 0.0, side_legend=None, note=None) -> tuple[float, ...]:
        """Place the panels. Unless `inner_x`, a panel with another right below it shows no x tick labels (for
        panels that all show the same time range); `right` points are kept free on the right (a colourbar), a figure
        `side_legend` goes at the top right and a `note` (a figure text) under the panels. Returns the panels'
        block (left, bottom, right, top), in points."""
        from matplotlib import rcParams
        fig = self.fig
        W, H = fig.get_figwidth() * 72.0, fig.get_figheight() * 72.0
        cells = self.cells
        if not inner_x:
            for (r, c), ax in cells.items():
                if (r + 1, c) in cells:
                    ax.tick_params(labelbottom=False)
        out = rcParams["xtick.major.size"] + rcParams["xtick.major.pad"]         # 3.5 + 3.5: the tick and its pad
        renderer = fig.canvas.get_renderer()
        legend_h = sum(lg.get_window_extent(renderer).height + lg.borderaxespad * lg.prop.get_size_in_points()
                       for lg in fig.legends if lg is not side_legend)
        side_w = 0.0
        if side_legend is not None:
            side_w = side_legend.get_window_extent(renderer).width + GAP
        note_h = note.get_window_extent(renderer).height + EDGE if note is not None else 0.0

        # sizes from the panel's own texts (their font sizes are those in force when they were made)
        def tick_size(axis):
            return axis.majorTicks[0].label1.get_fontsize()

        def label_h(axis):
            return text_wh("lp", axis.label.get_fontsize())[1] + axis.labelpad if axis.label.get_text() else 0.0

        def title_h(ax):
            return max((text_wh("lp", t.get_fontsize())[1] + rcParams["axes.titlepad"]
                        for t in (ax.title, ax._left_title, ax._right_title) if t.get_text()), default=0.0)

        def shows_x(ax):
            return ax.xaxis.get_tick_params()["labelbottom"]

        def ticks_below(ax):        # points under the panel: tick marks and tick labels
            return out + text_wh("0", tick_size(ax.xaxis))[1] if shows_x(ax) else rcParams["xtick.major.size"]

        def below(ax):              # and the x label
            return ticks_below(ax) + label_h(ax.xaxis)

        def ytick_w(ax):
            if not ax.yaxis.get_tick_params()["labelleft"]:
                return rcParams["ytick.major.size"]
            size = tick_size(ax.yaxis)
            return out + max((text_wh(s, size)[0] for s in tick_strings(ax.yaxis)), default=0.0)

        for _ in range(2):          # twice: a panel with a fixed aspect sets its limits (and tick labels) by its box
            cols = range(self.ncols)
            yw = [max((ytick_w(ax) for (r, c), ax in cells.items() if c == k), default=0.0) for k in cols]
            yl = [max((label_h(ax.yaxis) for (r, c), ax in cells.items() if c == k), default=0.0) for k in cols]
            left = [yw[k] + yl[k] for k in cols]
            gaps = [self.beside.get(k, 0.0) + GAP + left[k + 1] for k in range(self.ncols - 1)]
            x0 = EDGE + left[0]
            x1 = W - EDGE - max(self.beside.get(self.ncols - 1, 0.0), GAP - EDGE) - right - side_w
            widths = (x1 - x0 - sum(gaps)) * self.ratios / self.ratios.sum()
            xs = x0 + np.concatenate([[0.0], np.cumsum(widths[:-1] + np.asarray(gaps))])
            titles = [max((title_h(ax) for (r, c), ax in cells.items() if r == k), default=0.0)
                      for k in range(self.nrows)]
            under = [max((below(ax) for (r, c), ax in cells.items() if r == k and (r + 1, c) in cells), default=0.0)
                     for k in range(self.nrows)]
            last = max((below(ax) for (r, c), ax in cells.items() if r == self.nrows - 1), default=0.0)
            top_pad = legend_h + titles[0] + EDGE
            vgaps = [under[k] + titles[k + 1] + EDGE for k in range(self.nrows - 1)]
            y1, y0 = H - top_pad, EDGE + note_h + last
            height = (y1 - y0 - sum(vgaps)) / self.nrows
            tops = y1 - np.concatenate([[0.0], np.cumsum(height + np.asarray(vgaps))])
            for (r, c), ax in cells.items():
                ax.set_position((xs[c] / W, (tops[r] - height) / H, widths[c] / W, height / H))
                ax.apply_aspect()
            if all(ytick_w(ax) <= yw[c] for (r, c), ax in cells.items()):
                break
        from matplotlib.transforms import ScaledTranslation
        for (r, c), ax in cells.items():        # labelled or not: else each draw measures the tick labels to place them
            dy = ticks_below(ax) + ax.xaxis.labelpad
            ax.xaxis.set_label_coords(0.5, 0.0, ax.transAxes + ScaledTranslation(0, -dy / 72, fig.dpi_scale_trans))
            dx = yw[c] + ax.yaxis.labelpad
            ax.yaxis.set_label_coords(0.0, 0.5, ax.transAxes + ScaledTranslation(-dx / 72, 0, fig.dpi_scale_trans))
        if side_legend is not None:
            side_legend.set_bbox_to_anchor((1.0, y1 / H), transform=fig.transFigure)
        if note is not None:
            note.set(x=0.5, y=EDGE / H, va="bottom", ha="center")
        return x0, y0, x1, y1


def colorbar_beside(panels: Panels, cax, shrink: float = 0.9, width: float = 10.0, **arrange) -> None:
    """Arrange the panels (`arrange`: Panels.arrange's arguments) and place a colourbar's axes right of them,
    `shrink` of their height and centred on them, with room for its tick labels and label."""
    from matplotlib import rcParams
    fig = panels.fig
    W, H = fig.get_figwidth() * 72.0, fig.get_figheight() * 72.0
    size = cax.yaxis.majorTicks[0].label1.get_fontsize()
    lab_w = max((text_wh(s, size)[0] for minor in (False, True) for s in tick_strings(cax.yaxis, minor)),
                default=0.0)
    need = width + rcParams["ytick.major.size"] + rcParams["ytick.major.pad"] + lab_w + cax.yaxis.labelpad \
        + text_wh("lp", cax.yaxis.label.get_fontsize())[1] + EDGE
    x0, y0, x1, y1 = panels.arrange(right=need, **arrange)
    h = shrink * (y1 - y0)
    cax.set_position(((x1 + GAP) / W, (0.5 * (y0 + y1) - 0.5 * h) / H, width / W, h / H))
