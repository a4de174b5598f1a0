"""Real data without ground truth: the smoother's and the EKF's test2.bag trajectories, end points side by side."""
from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
from conftest import ROOT


def graphfuse(*args):
    res = subprocess.run([sys.executable, "-m", "graphfuse", *map(str, args)], capture_output=True, text=True,
                         cwd=ROOT, timeout=600)
    assert res.returncode == 0, res.stderr
    return res


def test_test2_end_points_plotted_next_to_each_other(tmp_path, test2_bag, shared_data):
    peer_yaml = shared_data / "robot_localization" / "test_ekf_localization_node_bag2.yaml"
    graphfuse("estimate", "ekf", test2_bag, "--config", peer_yaml, "-o", tmp_path / "ekf.mcap")
    graphfuse("estimate", "smoother", test2_bag, "-o", tmp_path / "smoother.mcap")
    out = graphfuse("compare", tmp_path / "ekf.npz", tmp_path / "smoother.npz", "-o", tmp_path / "end.png",
                    "--title", "test2.bag")
    png = (tmp_path / "end.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    ends = {m[0]: np.array([float(m[1]), float(m[2])]) for m in
            re.findall(r"^(\S+)\s+end point \(\s*(-?[\d.]+),\s*(-?[\d.]+),", out.stdout, re.M)}
    assert set(ends) == {"ekf", "smoother"}
    assert np.linalg.norm(ends["ekf"] - [1.0206, 3.4292]) < 0.1383      # the peer's own target and tolerance
    assert "end points ekf vs smoother" in out.stdout


def test_compare_rejects_what_is_not_a_log(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"nope")
    res = subprocess.run([sys.executable, "-m", "graphfuse", "compare", str(bad), "-o", str(tmp_path / "p.png")],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 2 and "not an EstimateLog" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "p.png").exists()
