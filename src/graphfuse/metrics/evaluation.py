"""Every metric that applies to one run: TrajectoryMetrics of a state table, Metrics of an EstimateLog.

The dataclasses' string annotations resolve here (typing.get_type_hints, graphfuse.io.results.typed_path), so
every record type they name is imported into this module.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from graphfuse.estimate_log import EstimateLog, StateTable
from graphfuse.metrics.association import Association, associate, pose_error
from graphfuse.metrics.consistency import Consistency, Coverage, consistency, coverage, nees_values
from graphfuse.metrics.dynamics import (BiasError, DropoutRecovery, TransformAge, TurnLag, bias_error,
                                        dropout_recovery, transform_age, turn_lag)
from graphfuse.metrics.endpoint import EndPoint, EndTarget, end_point
from graphfuse.metrics.innovations import InnovationStats, NisStats, innovation_components, nis_stats
from graphfuse.metrics.options import EvaluationOptions
from graphfuse.metrics.records import _Record, _series, to_json
from graphfuse.metrics.trajectory import (Ate, Heading, Rpe, Smoothness, align_se2, ate, heading, rpe,
                                          smoothness)
from graphfuse.metrics.truth import Truth, _sorted_unique, truth_from_recording
from graphfuse.recording import Recording

XY_YAW = (0, 1, 5)                 # indices of x, y, yaw in the 6-vector pose


@dataclass
class TrajectoryMetrics(_Record):
    """Everything judged on one state table (online or smoothed) against truth."""
    association: Association = field(default_factory=Association)
    ate: Ate | None = None
    ate_se2: Ate | None = None
    rpe: Rpe | None = None
    heading: Heading | None = None
    smoothness: Smoothness | None = None
    nees: Consistency | None = None          # (x, y, yaw), 3 dof
    coverage: Coverage | None = None
    turn_lag: TurnLag | None = None
    dropouts: list[DropoutRecovery] = field(default_factory=list)    # one per window
    gyro_bias: BiasError | None = None
    accel_bias: BiasError | None = None
    skipped: dict = field(default_factory=dict)     # metric -> why it does not apply
    series: dict = _series()                        # t, err (N,6), sigma (N,6), nees, bias series
    end_point: EndPoint | None = None               # against an end-point target (recordings without truth)


def evaluate_states(states: StateTable, truth: Truth, options: EvaluationOptions | None = None) -> TrajectoryMetrics:
    o = options or EvaluationOptions()
    a = associate(states, truth.t, o.max_gap_s)
    out = TrajectoryMetrics(a)
    if a.n_used == 0:
        out.skipped["all"] = "no truth stamp inside the estimate's time span"
        return out
    tp = truth.pose[a.truth_index]
    ep, cov = a.est["pose"], a.est["pose_cov"]
    err = pose_error(ep, tp)
    sig = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))
    idx = list(XY_YAW)
    err3, cov3 = err[:, idx], cov[:, idx][:, :, idx]
    nees3 = nees_values(err3, cov3)
    out.series = {"t": a.t, "err": err, "sigma": sig, "nees": nees3}

    out.ate = ate(ep, tp)
    if o.align_se2:
        out.ate_se2 = ate(ep, tp, align_se2(ep, tp))
    out.rpe = rpe(ep, tp, o.rpe_delta_m, o.rpe_all_pairs, o.rpe_rel_tol)
    if out.rpe.n_pairs == 0:
        out.skipped["rpe"] = f"truth travels less than rpe_delta_m = {o.rpe_delta_m} m"
    out.heading = heading(err[:, 5], sig[:, 5], a.t)
    own, _ = _sorted_unique(np.asarray(states.t, np.int64))      # at the estimate's own stamps, not the truth's
    out.smoothness = smoothness(states.t[own], states.pose[own], truth.t, truth.pose)
    if np.isfinite(nees3).any():
        out.nees = consistency(nees3, 3, o.confidence)
        out.coverage = coverage(err3, cov3, nees3)
    else:
        out.skipped["nees"] = out.skipped["coverage"] = "no finite positive-definite (x, y, yaw) covariance"
    out.turn_lag = turn_lag(states, truth, o)
    if out.turn_lag is None:
        out.skipped["turn_lag"] = "no yaw-rate variation in truth (or no overlap)"
    out.dropouts = [dropout_recovery(a.t, err, cov, nees3, int(t0), int(t1), o) for t0, t1 in o.dropouts]
    for name, cols in (("gyro_bias", slice(3, 6)), ("accel_bias", slice(0, 3))):
        tb, vb = getattr(truth, name + "_t"), getattr(truth, name)
        if tb is None:
            out.skipped[name] = "no ground-truth bias topic"
            continue
        res, ser = bias_error(states, tb, vb, cols, o)
        if res is None:
            out.skipped[name] = "the estimator has no bias state (or no overlap with truth)"
        setattr(out, name, res)
        if ser:
            out.series[name] = ser
    return out


@dataclass
class Metrics(_Record):
    """The JSON-serialisable evaluation record of one run (scenario, fault, estimator, seed)."""
    estimator: str = ""
    frame: str = ""
    truth_frame: str = ""
    options: dict = field(default_factory=dict)
    online: TrajectoryMetrics = field(default_factory=TrajectoryMetrics)
    smoothed: TrajectoryMetrics | None = None
    nis: dict[str, NisStats] = field(default_factory=dict)                        # per sensor
    innovations: dict[str, dict[str, InnovationStats]] = field(default_factory=dict)  # sensor -> variable
    transform_age: TransformAge | None = None
    skipped: dict = field(default_factory=dict)

    def to_json(self, series: bool = False, indent: int | None = 2) -> str:
        return to_json(self, series, indent)


def evaluate(log: EstimateLog, truth: Recording | Truth | None, options: EvaluationOptions | None = None,
             inputs: Recording | None = None, target: EndTarget | None = None) -> Metrics:
    """All metrics that apply to `log` against the ground-truth Recording (topics under /ground_truth/), or a
    Truth (e.g. from a TUM file), or none (a recording without truth: NIS, innovations and, with an end-point
    `target`, the end-point error). `inputs` (the estimator's input Recording) enables the transform age;
    `log.smoothed` is judged separately."""
    o = options or EvaluationOptions()
    tr = truth if isinstance(truth, Truth) or truth is None else truth_from_recording(truth, o)
    m = Metrics(log.estimator, log.frame, tr.frame if tr is not None else "", o.to_dict())
    if tr is not None and tr.frame and log.frame and tr.frame != log.frame:
        m.skipped["frame"] = (f"estimate frame '{log.frame}' differs from truth frame '{tr.frame}': compared "
                              f"as if equal; see ate_se2 for the aligned error")
    smoothed = log.smoothed is not None and len(log.smoothed)
    if tr is not None:
        m.online = evaluate_states(log.states, tr, o)
        if smoothed:
            m.smoothed = evaluate_states(log.smoothed, tr, o)
    else:
        m.online = TrajectoryMetrics(skipped={"all": "no reference trajectory"})
        if smoothed:
            m.smoothed = TrajectoryMetrics(skipped={"all": "no reference trajectory"})
    if target is not None:
        m.online.end_point = end_point(log.states, target)
        if smoothed:
            m.smoothed.end_point = end_point(log.smoothed, target)
    inn = log.innovations
    if inn is not None and len(inn):
        for sensor in sorted(set(inn.sensor.tolist())):
            sub = inn.for_sensor(sensor)
            m.nis[sensor] = nis_stats(sub, o.confidence)
            m.innovations[sensor] = innovation_components(sub, o.whiteness_lags)
    else:
        m.skipped["nis"] = "the log has no innovations"
    if inputs is not None:
        m.transform_age = transform_age(log.states.t, inputs, tuple(o.age_exclude_topics))
    else:
        m.skipped["transform_age"] = "no input Recording given"
    return m
