"""Chi-square consistency: bands, NEES, NEES over Monte-Carlo runs, k-sigma coverage."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.stats import chi2

from graphfuse.metrics.records import _Record

SIGMA_MASS = {k: math.erf(k / math.sqrt(2.0)) for k in (1, 2, 3)}   # 0.6827, 0.9545, 0.9973


def chi2_band(dof: int, n: int = 1, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the average of n independent chi-square(dof) values:
    [chi2.ppf(a/2, n*dof)/n, chi2.ppf(1-a/2, n*dof)/n] with a = 1 - confidence.
    n=1 is the per-sample band; n=N the band of a time average over N samples (one run) or of the average
    over N runs at one time step. Time-averaging treats samples as independent, which correlated filter errors
    are not, so the single-run band is optimistic (Bar-Shalom, Li, Kirubarajan 2001, 5.4)."""
    if n <= 0 or dof <= 0:
        return math.nan, math.nan
    a = 1.0 - confidence
    return float(chi2.ppf(a / 2, n * dof) / n), float(chi2.ppf(1 - a / 2, n * dof) / n)


def nees_values(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """eps_k = e_k' P_k^-1 e_k; NaN where P_k is not finite or not positive definite."""
    err, cov = np.asarray(err, float), np.asarray(cov, float)
    out = np.full(len(err), np.nan)
    good = np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(err), axis=1)
    _whitened_norms(err, cov, np.flatnonzero(good), out)
    return out


def _whitened_norms(err: np.ndarray, cov: np.ndarray, idx: np.ndarray, out: np.ndarray) -> None:
    """out[k] = |L_k^-1 e_k|^2 with P_k = L_k L_k' for the samples `idx`, all in one stacked Cholesky; when
    some P_k is not positive definite (numpy then refuses the whole stack) the stack is halved until each
    refusing sample stands alone and is left NaN."""
    if idx.size == 0:
        return
    try:
        L = np.linalg.cholesky(cov[idx])
    except np.linalg.LinAlgError:
        if idx.size > 1:
            half = idx.size // 2
            _whitened_norms(err, cov, idx[:half], out)
            _whitened_norms(err, cov, idx[half:], out)
        return
    z = np.linalg.solve(L, err[idx][..., None])[..., 0]      # whitened errors: |z|^2 = e' P^-1 e
    out[idx] = np.einsum("ij,ij->i", z, z)


@dataclass
class Consistency(_Record):
    """Chi-square consistency of a sequence of NEES or NIS values of `dof` degrees of freedom.
    mean_in_band: the time average lies in chi2_band(dof, n); fraction_in_band: share of samples inside the
    per-sample band chi2_band(dof, 1) (nominally `confidence`)."""
    dof: int = 0
    n: int = 0
    n_invalid: int = 0                      # samples without a usable (finite, positive definite) covariance
    mean: float = math.nan
    mean_per_dof: float = math.nan
    band_mean: tuple[float, float] = (math.nan, math.nan)
    mean_in_band: bool | None = None
    band_sample: tuple[float, float] = (math.nan, math.nan)
    fraction_in_band: float = math.nan
    fraction_above: float = math.nan
    fraction_below: float = math.nan


def consistency(values: np.ndarray, dof: int, confidence: float = 0.95) -> Consistency:
    v = np.asarray(values, float)
    fin = v[np.isfinite(v)]
    n = len(fin)
    if n == 0:
        return Consistency(dof, 0, len(v))
    lo, hi = chi2_band(dof, n, confidence)
    slo, shi = chi2_band(dof, 1, confidence)
    m = float(fin.mean())
    return Consistency(dof, n, len(v) - n, m, m / dof, (lo, hi), bool(lo <= m <= hi), (slo, shi),
                       float(np.mean((fin >= slo) & (fin <= shi))), float(np.mean(fin > shi)),
                       float(np.mean(fin < slo)))


@dataclass
class RunsConsistency(_Record):
    """NEES averaged over N Monte-Carlo runs at each time step, eps_bar_k = (1/N) sum_r eps_rk, against the
    band chi2_band(dof, N) (chi-square with N*dof dof, divided by N)."""
    n_runs: int = 0
    dof: int = 0
    band: tuple[float, float] = (math.nan, math.nan)
    fraction_in_band: float = math.nan
    mean: float = math.nan
    mean_nees: np.ndarray = field(default_factory=lambda: np.zeros(0), metadata={"series": True})


def nees_over_runs(nees_runs: Sequence[np.ndarray], dof: int = 3, confidence: float = 0.95) -> RunsConsistency:
    """nees_runs: one NEES array per run on common time steps (equal lengths)."""
    arr = np.vstack([np.asarray(r, float) for r in nees_runs])
    mean_k = arr.mean(axis=0)           # NaN where any run lacks a value
    lo, hi = chi2_band(dof, arr.shape[0], confidence)
    fin = mean_k[np.isfinite(mean_k)]
    return RunsConsistency(arr.shape[0], dof, (lo, hi),
                           float(np.mean((fin >= lo) & (fin <= hi))) if len(fin) else math.nan,
                           float(fin.mean()) if len(fin) else math.nan, mean_k)


@dataclass
class Coverage(_Record):
    """Share of samples inside k-sigma, k = 1, 2, 3.
    Per component c in (x, y, yaw): |e_c| <= k sqrt(P_cc). Joint ('mahalanobis'): the NEES of (x, y, yaw) is
    <= chi2.ppf(m_k, 3), the ellipsoid holding the same Gaussian mass m_k = erf(k/sqrt 2) as +-k sigma in 1D.
    For honest Gaussian errors every entry is near `expected` = {1: 0.683, 2: 0.954, 3: 0.997}."""
    n: int = 0
    x: dict = field(default_factory=dict)
    y: dict = field(default_factory=dict)
    yaw: dict = field(default_factory=dict)
    mahalanobis: dict[int, float] = field(default_factory=dict)
    expected: dict = field(default_factory=lambda: dict(SIGMA_MASS))


def coverage(err3: np.ndarray, cov3: np.ndarray, nees3: np.ndarray | None = None) -> Coverage:
    err3, cov3 = np.asarray(err3, float), np.asarray(cov3, float)
    nees3 = nees_values(err3, cov3) if nees3 is None else nees3
    ok = np.isfinite(nees3)
    if not ok.any():
        return Coverage()
    e, sig = np.abs(err3[ok]), np.sqrt(np.diagonal(cov3[ok], axis1=1, axis2=2))
    out = Coverage(int(ok.sum()))
    for c, name in enumerate(("x", "y", "yaw")):
        setattr(out, name, {k: float(np.mean(e[:, c] <= k * sig[:, c])) for k in (1, 2, 3)})
    out.mahalanobis = {k: float(np.mean(nees3[ok] <= chi2.ppf(SIGMA_MASS[k], 3))) for k in (1, 2, 3)}
    return out
