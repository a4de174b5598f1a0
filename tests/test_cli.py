"""The command line: one-line errors and non-zero exits on bad input, never a traceback or a half-written file."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, scenario_path


def graphfuse(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "graphfuse", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=300)


def assert_clean_error(res, *needles):
    assert res.returncode != 0
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_simulate_then_info(tmp_path):
    out = tmp_path / "sts.mcap"
    res = graphfuse("simulate", scenario_path("straight_turn_straight"), "-o", out)
    assert res.returncode == 0, res.stderr
    info = graphfuse("info", out)
    assert info.returncode == 0, info.stderr
    assert "/imu/data" in info.stdout and "sensor_msgs/msg/Imu" in info.stdout and "100.00Hz" in info.stdout
    assert "base_link -> imu_link" in info.stdout
    js = graphfuse("info", out, "--json")
    import json
    summary = json.loads(js.stdout)
    counts = {t["topic"]: t["count"] for t in summary["topics"]}
    assert counts["/wheel/odom"] == 1733 and counts["/scan"] == 347


def test_missing_file(tmp_path):
    assert_clean_error(graphfuse("info", tmp_path / "nope.bag"), "nope.bag", "no such bag")
    assert_clean_error(graphfuse("simulate", tmp_path / "nope.toml", "-o", tmp_path / "x"), "nope.toml", "not a file")
    assert not (tmp_path / "x").exists()


def test_corrupt_and_truncated_bags(tmp_path):
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"this is not a bag\n" * 10)
    assert_clean_error(graphfuse("info", garbage), "garbage.bag", "corrupt")
    good = tmp_path / "good"
    assert graphfuse("simulate", scenario_path("straight_turn_straight"), "-o", good).returncode == 0
    trunc = tmp_path / "trunc"
    shutil.copytree(good, trunc)
    mcap = trunc / "good_0.mcap"                  # ROS 2 names the file <name>_0.mcap
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    assert_clean_error(graphfuse("info", trunc), "trunc", "corrupt")


def test_invalid_scenario_leaves_no_output(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(scenario_path("straight_turn_straight").read_text().replace("wheel_base = 0.5", "wheel_base = -2"))
    out = tmp_path / "out.mcap"
    assert_clean_error(graphfuse("simulate", bad, "-o", out), "bad.toml", "rover.wheel_base", "found float -2.0")
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "graphfuse"
    if not exe.exists():
        pytest.skip("graphfuse console script not on this interpreter's bin (not an installed venv)")
    res = subprocess.run([str(exe), "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "simulate" in res.stdout


def test_a_scenario_name_works_where_a_path_does_and_help_lists_the_names(tmp_path, capsys):
    """Before: `graphfuse simulate loop` failed while `graphfuse run default` accepted a name."""
    from graphfuse.cli import build_parser, main
    assert main(["simulate", "straight_turn_straight", "-o", str(tmp_path / "s")]) == 0
    assert (tmp_path / "s" / "metadata.yaml").is_file()
    assert main(["simulate", "no_such", "-o", str(tmp_path / "t")]) == 2
    assert "names: corridor" in capsys.readouterr().err
    text = build_parser().format_help() + build_parser()._subparsers._group_actions[0].choices["estimate"].format_help()
    assert "smoother-fixed-lag" in text and "amcl" in text


def test_a_closed_pipe_ends_quietly(tmp_path):
    """Before: `graphfuse info ... | head` printed a BrokenPipeError traceback."""
    from graphfuse.io.bag import write_bag
    from graphfuse.sim import load_scenario, simulate
    write_bag(simulate(load_scenario(scenario_path("straight_turn_straight"))), tmp_path / "b")
    proc = subprocess.Popen([sys.executable, "-m", "graphfuse", "info", str(tmp_path / "b")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()                       # the reader is gone before the first line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and "Traceback" not in err, err
