"""graphfuse repair BAG -o FIXED [--config ekf.yaml] [--json] [--force] [--dry-run]: undo the faults the checker names.

The checker's findings (graphfuse check) decide what is corrected: an IMU time offset (header stamps shifted back
by the estimated offset), an IMU axis sign flip (the axis along base z negated where the evidence says so), exact
duplicate messages (removed). graphfuse.repair documents each and what it refuses. One line per correction and
per refusal, with its evidence; every correction is recorded in the output's metadata ("repairs").
With --config the robot_localization parameters are checked too: duplicated evidence in them is refused with the
keys to change (a bag repair never edits a config).

Exit status: 0 done (also when nothing needed correcting), 1 faults found that cannot be repaired (the output
still holds the corrections that could be made), 2 bad input or usage (nothing written).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from graphfuse.atomic import guard_outputs
from graphfuse.io.bag import read_bag, write_bag

EXIT_REFUSED = 1


def add_parser(sub) -> None:
    p = sub.add_parser("repair", help="undo the faults the checker names (IMU time offset, axis sign, duplicates)",
                       description=__doc__.splitlines()[0])
    p.add_argument("input", help="input bag (ROS 1 .bag or rosbag2 folder)")
    p.add_argument("-o", "--output", required=True, help="output rosbag2 MCAP bag (replaced atomically; never the input)")
    p.add_argument("--config", help="robot_localization parameter YAML: also check the sensor configs")
    p.add_argument("--json", action="store_true", help="print the corrections and refusals as JSON")
    p.add_argument("--force", action="store_true", help="replace an existing output that is not a bag")
    p.add_argument("--dry-run", action="store_true", help="say what would be corrected; write nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from graphfuse.contracts import check_recording
    from graphfuse.repair import repair_recording

    guard_outputs([Path(args.output)], [args.input], args.force)
    rl = None
    if args.config:
        from graphfuse.io.rl_params import load_rl_params
        rl = load_rl_params(args.config)
    rec = read_bag(args.input)
    result = repair_recording(rec, check_recording(rec, rl), rl_params=rl)
    written = None
    if not args.dry_run:
        written = write_bag(result.recording, args.output)
    if args.json:
        print(json.dumps(result.to_dict() | {"input": str(args.input), "output": str(written) if written else None,
                                             "dry_run": bool(args.dry_run)}, indent=2))
    else:
        for c in result.corrections:
            print(f"corrected  {c.topic}  {c.kind}: {c.message}")
        for r in result.refusals:
            print(f"REFUSED    {r.topic or '(bag)'}  {r.kind}: {r.reason}")
        if not result.corrections and not result.refusals:
            print(f"nothing to repair in {args.input}")
    what = f"{len(result.corrections)} correction(s), {len(result.refusals)} refused"
    if args.dry_run:
        print(f"dry run: {what}; nothing written", file=sys.stderr)
    else:
        print(f"wrote {written}: {what}", file=sys.stderr)
    return EXIT_REFUSED if result.refusals else 0
