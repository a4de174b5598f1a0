"""`ekf-scan`: the EKF baseline fed the scan-match increments as one more twist measurement.

The increments come from graphfuse.scanmatch.topic.scan_match_topic (consecutive-scan ICP, covariance with
degenerate directions inflated) and are added to the inputs as /scan_match/twist; the EKF is found through
the registry like any estimator and reads configs/sim_rover_scan.yaml (beside this module) by default, so the study
can compare what the smoother can correct (loop closures) with what a filter fusing the same scan evidence
cannot.
"""
from __future__ import annotations

from importlib.resources import files

from graphfuse import registry
from graphfuse.estimate_log import EstimateLog
from graphfuse.recording import Recording
from graphfuse.scanmatch.topic import scan_match_topic

TOPIC = "/scan_match/twist"


class ScanFedEkf:
    def __init__(self, name: str, base: str):
        self.name, self.base = name, base

    def load_config(self, path: str | None = None, static_tf=(), **options):
        if path is None:
            path = str(files("baselines.ekf").joinpath("configs/sim_rover_scan.yaml"))
        return registry.get(self.base).load_config(path, static_tf=static_tf, **options)

    def run(self, inputs: Recording, config) -> EstimateLog:
        rec = inputs
        if TOPIC not in inputs.topics:
            rec = Recording(dict(inputs.topics), dict(inputs.metadata), list(inputs.unused))
            rec.topics[TOPIC] = scan_match_topic(inputs, name=TOPIC)
        log = registry.get(self.base).run(rec, config)
        log.estimator = self.name
        return log


EKF_SCAN = ScanFedEkf("ekf-scan", "ekf")
EKF_BIAS_SCAN = ScanFedEkf("ekf+bias-scan", "ekf+bias")
