"""Results as plain, JSON-ready data: the one conversion every saved record goes through."""
from __future__ import annotations

import math
from dataclasses import is_dataclass

import numpy as np


def to_plain(v, series: bool = False):
    """Recursively turn results into JSON-ready data: numpy scalars and arrays become Python numbers and
    lists, dict keys strings, NaN/inf None (strict JSON has neither). Dataclass records with `to_dict` are
    converted through it (`series` says whether long time series are kept)."""
    if is_dataclass(v) and not isinstance(v, type) and hasattr(v, "to_dict"):
        return v.to_dict(series=series)
    if isinstance(v, dict):
        return {str(k): to_plain(x, series) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_plain(x, series) for x in v]
    if isinstance(v, np.ndarray):
        return to_plain(v.tolist(), series)
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    return v
