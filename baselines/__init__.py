"""Baseline estimators; each depends on graphfuse contracts (Recording in, EstimateLog out)."""
