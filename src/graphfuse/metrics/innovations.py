"""Filter innovations: NIS against its chi-square bands, bias and whiteness of the normalised innovations."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from graphfuse.estimate_log import InnovationTable
from graphfuse.metrics.consistency import Consistency, consistency
from graphfuse.metrics.records import _Record


@dataclass
class NisStats(_Record):
    """NIS of one sensor; each row is judged against the band of its own dimension (`by_dim`)."""
    n: int = 0
    accepted_fraction: float = math.nan
    mean: float = math.nan
    fraction_in_band: float = math.nan       # rows inside their per-sample band chi2_band(dim, 1)
    by_dim: dict[int, Consistency] = field(default_factory=dict)   # per measurement dimension


def nis_stats(table: InnovationTable, confidence: float = 0.95) -> NisStats:
    if len(table) == 0:
        return NisStats()
    by_dim, inside = {}, np.zeros(len(table), bool)
    for d in np.unique(table.dim):
        m = table.dim == d
        c = consistency(table.nis[m], int(d), confidence)
        by_dim[int(d)] = c
        inside[m] = (table.nis[m] >= c.band_sample[0]) & (table.nis[m] <= c.band_sample[1])
    return NisStats(len(table), float(np.mean(table.accepted)), float(np.nanmean(table.nis)),
                    float(np.mean(inside)), by_dim)


def autocorrelation(z: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised sample autocorrelation rho(l) = sum_t (z_t - m)(z_{t+l} - m) / sum_t (z_t - m)^2, l = 1..max_lag
    (biased estimator, as in Box-Jenkins; white noise has rho(l) ~ N(0, 1/N))."""
    z = np.asarray(z, float)
    zc = z - z.mean()
    den = float(zc @ zc)
    if den <= 0:
        return np.full(max_lag, np.nan)
    return np.array([float(zc[:-l] @ zc[l:]) / den if l < len(z) else np.nan for l in range(1, max_lag + 1)])


@dataclass
class InnovationStats(_Record):
    """One innovation component of one sensor, in time order. z = y / sqrt(S_cc) is the normalised innovation.
    Unbiased: |mean(z)| <= 1.96/sqrt(n). White: rho(l) within +-1.96/sqrt(n) for l = 1..L (about 5 % outside by
    chance)."""
    n: int = 0
    mean: float = math.nan                   # of y, in the measurement's units
    mean_normalized: float = math.nan
    std_normalized: float = math.nan
    mean_band: float = math.nan              # 1.96/sqrt(n)
    mean_in_band: bool | None = None
    autocorrelation: list[float] = field(default_factory=list)     # rho(1..L)
    whiteness_band: float = math.nan         # 1.96/sqrt(n)
    fraction_lags_outside: float = math.nan
    max_abs_autocorrelation: float = math.nan


def innovation_stats(y: np.ndarray, s: np.ndarray, max_lag: int = 10) -> InnovationStats:
    y, s = np.asarray(y, float), np.asarray(s, float)
    ok = np.isfinite(y) & np.isfinite(s) & (s > 0)
    y, s = y[ok], s[ok]
    n = len(y)
    if n < 2:
        return InnovationStats(n)
    z = y / np.sqrt(s)
    band = 1.96 / math.sqrt(n)
    rho = autocorrelation(z, max_lag)
    fin = rho[np.isfinite(rho)]
    return InnovationStats(n, float(y.mean()), float(z.mean()), float(z.std(ddof=1)), band,
                           bool(abs(z.mean()) <= band), rho.tolist(), band,
                           float(np.mean(np.abs(fin) > band)) if len(fin) else math.nan,
                           float(np.abs(fin).max()) if len(fin) else math.nan)


def innovation_components(table: InnovationTable, max_lag: int = 10) -> dict[str, InnovationStats]:
    """Per variable name (from the `variables` column) of one sensor's innovations."""
    series: dict[str, tuple[list, list]] = {}
    for r in np.argsort(table.t, kind="stable"):
        for c, name in enumerate(str(table.variables[r]).split(",")):
            if name and c < table.dim[r]:
                ys, ss = series.setdefault(name, ([], []))
                ys.append(table.y[r, c])
                ss.append(table.S[r, c, c])
    return {name: innovation_stats(np.array(ys), np.array(ss), max_lag) for name, (ys, ss) in series.items()}
