"""The study report (results/<study>/report.html): `page` lays it out, `figures` draws each case's plots."""
from graphfuse.report.figures import fig_end_points
from graphfuse.report.page import build_report, write_report

__all__ = ["build_report", "fig_end_points", "write_report"]
