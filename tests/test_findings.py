"""The findings are computed from the summary rows: each verdict follows from the numbers and its threshold."""
from __future__ import annotations

import math

import pytest

from graphfuse.findings import (THRESHOLDS, build_findings, cell_text, consistency_verdict, exposed,
                                findings_markdown)
from graphfuse.metrics import chi2_band


def row(fault, est, ate, nees=3.0, nis=1.0, band=0.95, **kw):
    return {"scenario": "loop", "fault": fault, "estimator": est, "seed": 2, "status": "ok", "ate_m": ate,
            "nees_mean": nees, "nis_mean_per_dof_max": nis, "nis_in_band": band, **kw}


def summary(rows):
    return {"scenarios": ["loop"], "faults": ["nominal", "imu_sign_flip", "imu_r_x10"],
            "estimators": sorted({r["estimator"] for r in rows}), "rows": rows}


def test_consistency_verdict_uses_the_chi_square_band_of_three_dof():
    lo, hi = chi2_band(3, 1, THRESHOLDS["confidence"])
    assert consistency_verdict(3.0) == "consistent"
    assert consistency_verdict(hi * 1.01) == "overconfident" and consistency_verdict(lo * 0.99) == "too cautious"
    assert consistency_verdict(None) is None and consistency_verdict(math.nan) is None


def test_exposed_by_nis_growth_or_by_the_band_share_falling():
    nominal = row("nominal", "a", 0.1)
    assert exposed(row("f", "a", 1.0, nis=10.0), nominal)
    assert exposed(row("f", "a", 1.0, band=0.80), nominal)
    assert not exposed(row("f", "a", 1.0, nis=1.5, band=0.93), nominal)
    assert exposed(row("f", "a", 1.0, nis=None, band=None), nominal) is None


def test_a_fault_that_hurt_without_the_nis_showing_it_is_named_silent():
    rows = [row("nominal", "shown", 0.10), row("imu_sign_flip", "shown", 2.0, nis=40.0),
            row("nominal", "silent", 0.10), row("imu_sign_flip", "silent", 3.0, nees=400.0),
            row("nominal", "robust", 0.10), row("imu_sign_flip", "robust", 0.11)]
    f = build_findings(summary(rows))
    m = f["matrices"]["loop"]
    assert m["shown"]["imu_sign_flip"]["ratio"] == pytest.approx(20.0)
    assert m["shown"]["imu_sign_flip"]["hurt"] and m["shown"]["imu_sign_flip"]["exposed"]
    assert m["silent"]["imu_sign_flip"]["hurt"] and m["silent"]["imu_sign_flip"]["exposed"] is False
    assert not m["robust"]["imu_sign_flip"]["hurt"]
    assert m["silent"]["imu_sign_flip"]["verdict"] == "overconfident"
    flip = next(s for s in f["statements"] if s["kind"] == "fault" and s["fault"] == "imu_sign_flip")
    assert flip["numbers"] == {"hurt": 2, "exposed": 1, "silent": 1, "without_innovations": 0, "absorbed": 1,
                               "made_overconfident": 1}
    assert "silent on loop" in flip["text"] and "smooth and wrong" in flip["text"]
    assert cell_text("imu_sign_flip", m["silent"]["imu_sign_flip"]) == "×30.00 ▲ over silent!"
    assert "| silent | 0.100 m ✓ | ×30.00 ▲ over silent! |" in findings_markdown(f, summary(rows)["faults"])


def test_duplicated_evidence_that_leaves_the_ate_shows_as_overconfidence():
    rows = [row("nominal", "a", 0.10, nees=3.0), row("imu_r_x10", "a", 0.09, nees=40.0),
            row("nominal", "b", 0.10, nees=3.0, nis=None, band=None),
            row("imu_r_x10", "b", 1.0, nees=3.0, nis=None, band=None)]
    f = build_findings(summary(rows))
    st = next(s for s in f["statements"] if s["kind"] == "fault" and s["fault"] == "imu_r_x10")
    assert st["numbers"]["made_overconfident"] == 1 and "(mean NEES: a on loop 40)" in st["text"]
    assert st["numbers"]["without_innovations"] == 1 and cell_text("imu_r_x10", f["matrices"]["loop"]["b"][
        "imu_r_x10"]) == "×10.00 ✓ no NIS"


def test_a_small_absolute_growth_is_not_harm():
    rows = [row("nominal", "a", 0.010), row("imu_sign_flip", "a", 0.025)]       # x2.5 but +1.5 cm
    assert build_findings(summary(rows))["matrices"]["loop"]["a"]["imu_sign_flip"]["hurt"] is False


def test_bias_recovery_in_sigmas_and_the_smoothness_ratio():
    rows = [row("nominal", "b", 0.1, gyro_bias_error_z=0.001, gyro_bias_sigma_z=0.0004, step_rms_m=0.004,
                step_rms_yaw_rad=0.001),
            row("imu_r_x10", "b", 0.1, step_rms_m=0.002, step_rms_yaw_rad=0.0015)]
    f = build_findings(summary(rows))
    bias = next(s for s in f["statements"] if s["kind"] == "bias")
    assert bias["numbers"]["loop"]["sigmas"] == pytest.approx(2.5) and "in 0 of 1" in bias["text"]
    sm = next(s for s in f["statements"] if s["kind"] == "smoothness")
    assert sm["numbers"]["b"]["step_ratio"] == pytest.approx(0.5)
    assert sm["numbers"]["b"]["yaw_step_ratio"] == pytest.approx(1.5)
