"""`graphfuse estimate ESTIMATOR BAG -o OUT.mcap`: run one estimator on a bag; write its output bag
(/odometry/filtered, /tf, /diagnostics) and its EstimateLog as OUT.npz beside it."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from graphfuse.errors import GraphfuseError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("estimate", help="run an estimator on a bag; write the estimate bag and log",
                              description=__doc__)
    from graphfuse import registry
    p.add_argument("estimator", choices=registry.available(), metavar="ESTIMATOR",
                   help="one of: " + ", ".join(registry.available()))
    p.add_argument("bag", help="input bag (ROS 1 .bag or rosbag2 folder)")
    p.add_argument("--config", help="estimator config (for the EKF: robot_localization's parameter YAML)")
    p.add_argument("--static-tf", action="append", default=[], metavar="'X Y Z YAW PITCH ROLL PARENT CHILD'",
                   help="a static transform the bag lacks (static_transform_publisher's order); repeatable")
    p.add_argument("--static-tf-file", help="a file of such lines ('#' starts a comment)")
    p.add_argument("-o", "--output", required=True, help="output: NAME writes the rosbag2 folder NAME/ with "
                                                          "NAME_0.mcap (as ros2 bag record -o does); FILE.mcap writes "
                                                          "that one MCAP file (Foxglove opens it); the log goes to "
                                                          "the same name with .npz")
    p.add_argument("--force", action="store_true", help="replace an existing output that is not a previous "
                                                        "estimate bag (never the input)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="options",
                   help="an estimator option, validated like a config key (repeatable), e.g. map=map.yaml (amcl), "
                        "keyframes.rate=5 (smoother), imu_variance_scale=10 (ekf); VALUE is read as TOML "
                        "(5, 0.1, true, \"text\") or else taken as text")
    p.add_argument("--strict", action="store_true", help="exit 1 when the run finished with warnings")
    p.set_defaults(func=run)


def parse_options(items: list[str]) -> dict:
    """--set KEY=VALUE pairs: VALUE as a TOML value when it parses as one, else as text."""
    import tomllib
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise GraphfuseError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


def say_what_happened(name: str, log, first: int = 3) -> list[str]:
    """The warnings and errors of a run grouped by source, the first few of each with their count."""
    lines = []
    for level, source, n, messages in log.diagnostics.grouped(first=first):
        lines.append(f"{name}: {level.name} {source}: {n} message{'s' if n != 1 else ''}"
                     + (":" if messages else ""))
        lines += [f"    {m}" for m in messages]
        if n > len(messages):
            lines.append(f"    ... {n - len(messages)} more")
    return lines


class NoEstimate(GraphfuseError):
    exit_code = 3           # ran, but no usable estimate remains


def _is_estimate_bag(path: Path) -> bool:
    """A rosbag2 folder or an MCAP file that holds /odometry/filtered: what an earlier `graphfuse estimate`
    wrote."""
    meta = path / "metadata.yaml"
    if path.is_dir():
        return meta.is_file() and "/odometry/filtered" in meta.read_text(errors="replace")
    if path.is_file() and path.suffix == ".mcap":
        try:
            from rosbags.rosbag2 import Reader
            with Reader(path) as r:
                return any(c.topic == "/odometry/filtered" for c in r.connections)
        except Exception:
            return False
    return False


def _static_tf_lines(args) -> list[str]:
    lines = list(args.static_tf)
    if args.static_tf_file:
        f = Path(args.static_tf_file)
        if not f.is_file():
            raise GraphfuseError(f"{f}: no such static-TF file")
        for k, line in enumerate(f.read_text().splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if line:
                from graphfuse.transforms import parse_static_tf
                parse_static_tf(line, where=f"{f}:{k}")      # fail early, naming the line
                lines.append(line)
    return lines


def run(args) -> int:
    from graphfuse import registry
    from graphfuse.atomic import atomic_set, guard_outputs
    from graphfuse.io.bag import read_bag
    from graphfuse.io.estimate_bag import write_estimate_bag
    from graphfuse import progress
    from graphfuse.progress import Progress

    out = Path(args.output)
    if out.suffix == ".npz":
        raise GraphfuseError(f"-o {out}: names the estimate bag, and its log goes beside it as .npz; give NAME or "
                             f"NAME.mcap")
    npz = out.with_suffix(".npz") if out.suffix else out.parent / (out.name + ".npz")
    if npz.is_dir() and not args.force:
        raise GraphfuseError(f"{npz}: exists and is a folder; not replaced (use --force)")
    guard_outputs([out, npz], [args.bag], args.force, previous=_is_estimate_bag)
    estimator = registry.get(args.estimator)
    config = estimator.load_config(args.config, static_tf=_static_tf_lines(args), **parse_options(args.options))
    bar = Progress(f"reading {args.bag}", 1)
    recording = read_bag(args.bag, progress=bar)
    bar.close()
    for line in recording.unused:
        print(f"graphfuse estimate: note: {line}", file=sys.stderr)
    tf = recording.topics.get("/tf")
    if tf is not None and len(tf):
        pairs = {(str(a), str(b)) for a, b in zip(tf.frame_id, tf["child_frame_id"])}
        base = getattr(getattr(config, "params", None), "base_link_frame", "base_link")
        owners = sorted(f"{a} -> {b}" for a, b in pairs if b == base)
        if owners:
            print(f"graphfuse estimate: warning: the input already publishes /tf {', '.join(owners)}; the output's "
                  f"/tf is the estimator's only (a second publisher would be a competing-TF fault)", file=sys.stderr)
    bar = Progress(f"{args.estimator} on {(recording.end_ns - recording.start_ns) * 1e-9:.1f} s of data", 1)
    with progress.reporting(bar):
        log = registry.run_estimator(args.estimator, recording, config)
    bar.close()
    for note in log.meta.get("notes", []):        # which topics, frames and config were used
        print(f"{args.estimator}: {note}", file=sys.stderr)
    first = next((m for lvl, m in zip(log.diagnostics.level, log.diagnostics.message) if lvl >= 2), "")
    why = (f" (first error: {first})" if first else "")
    if len(log.states) == 0:
        print("\n".join(say_what_happened(args.estimator, log)), file=sys.stderr)
        raise NoEstimate(f"{args.estimator} produced no state from {args.bag}; nothing written{why}")
    if not (np.isfinite(log.states.pose).all() and np.isfinite(log.states.pose_cov).all()):
        raise NoEstimate(f"{args.estimator} produced non-finite states from {args.bag}; nothing written{why}")
    inputs, _ = recording.split_truth()
    with atomic_set(out, npz) as (staged_bag, staged_npz):     # the bag and its log land together or not at all
        write_estimate_bag(log, staged_bag, inputs, single_file=out.suffix == ".mcap")
        log.save(staged_npz)
    errors = int(np.sum(log.diagnostics.level >= 2))
    warns = int(np.sum(log.diagnostics.level == 1))
    print(f"{args.estimator}: {len(log.states)} states, {len(log.innovations)} innovations "
          f"({int(np.sum(~log.innovations.accepted))} rejected), {warns} warnings, {errors} errors; "
          f"wrote {out} and {npz}")
    lines = say_what_happened(args.estimator, log)
    if lines:
        print("\n".join(lines), file=sys.stderr)
    absent = log.meta.get("absent_sensors") or []
    if absent:
        raise NoEstimate(f"{args.estimator}: the config names {', '.join(absent)}, not in {args.bag}: the estimate "
                         f"was written without {'it' if len(absent) == 1 else 'them'}")
    if args.strict and warns + errors:
        print(f"graphfuse estimate: --strict: {warns} warnings, {errors} errors", file=sys.stderr)
        return 1
    return 0
