"""Plain data: the base of every result record, JSON text of a result, and the shared time unit."""
from __future__ import annotations

import json
from dataclasses import field, fields

from graphfuse.plain import to_plain

NS = 1_000_000_000                 # ns per second: stamps are int64 ns at rest, float seconds inside the maths


class _Record:
    """to_dict(): every field as plain data; fields marked metadata={'series': True} (time series, can be
    long) only with series=True."""

    def to_dict(self, series: bool = False) -> dict:
        return {f.name: to_plain(getattr(self, f.name), series) for f in fields(self)
                if series or not f.metadata.get("series")}


def _series():
    return field(default_factory=dict, metadata={"series": True})


def to_json(record, series: bool = False, indent: int | None = 2) -> str:
    """JSON text of a result (NaN -> null); strict JSON (allow_nan=False)."""
    data = record.to_dict(series=series) if hasattr(record, "to_dict") else to_plain(record, series)
    return json.dumps(data, indent=indent, sort_keys=True, allow_nan=False)
