"""How to evaluate: the options every metric reads, stored in the Metrics record."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from graphfuse.metrics.records import _Record


@dataclass
class EvaluationOptions(_Record):
    """How to evaluate; stored in the Metrics record so a result says how it was computed."""
    max_gap_s: float = 0.5                  # longest estimate gap interpolated across
    align_se2: bool = True                  # also report ATE after SE(2) alignment
    rpe_delta_m: float = 1.0                # RPE segment length, travelled distance along truth
    rpe_all_pairs: bool = False             # evo's consecutive pairs (False) or all pairs (True)
    rpe_rel_tol: float = 0.1                # all-pairs distance tolerance, fraction of delta (evo's default)
    confidence: float = 0.95                # two-sided chi-square band probability
    whiteness_lags: int = 10                # autocorrelation lags 1..L
    lag_max_s: float = 1.0                  # turn-lag search window +-
    lag_dt_s: float | None = None           # turn-lag resampling step; None: median truth step
    dropouts: Sequence[tuple[int, int]] = ()  # windows [t0_ns, t1_ns] of input dropouts
    recovery_quantile: float = 1.0          # nominal band = this quantile of the pre-dropout values (1: max)
    recovery_hold_s: float = 1.0            # must stay in band this long to count as recovered
    recovery_pre_s: float | None = None     # pre-dropout period length; None: everything before t0
    odom_topic: str = "/ground_truth/odom"
    gyro_bias_topic: str = "/ground_truth/gyro_bias"
    accel_bias_topic: str = "/ground_truth/accel_bias"
    age_exclude_topics: Sequence[str] = ("/tf_static", "/diagnostics")
