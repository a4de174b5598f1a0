"""graphfuse fault IN -o OUT [--imu-sign z] [--time-offset imu=+0.100] [--dropout imu=30:40] ...: inject faults.

Faults apply in the order given on the command line; each is recorded in the output bag's metadata
(graphfuse.faults documents the kinds and their parameters, shared with scenario and study files).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from graphfuse.atomic import guard_outputs
from graphfuse.errors import GraphfuseError
from graphfuse.faults import FAULTS, parse_fault_option, parse_fault_spec
from graphfuse.io.bag import read_bag, write_bag
from graphfuse.progress import Progress

# CLI option -> fault kind (the option's value is the kind's short form).
OPTIONS = {
    "--imu-sign": "imu-sign",
    "--time-offset": "time-offset",
    "--dropout": "dropout",
    "--outliers": "outliers",
    "--competing-tf": "competing-tf",
    "--wrong-frame": "wrong-frame",
    "--covariance": "covariance",
    "--covariance-scale": "covariance-scale",
    "--wheel-slip": "wheel-slip",
}


def _ordered(kind: str | None):
    """An argparse action collecting (kind, value) pairs in command-line order: the order faults apply in."""
    class Ordered(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            items = list(getattr(namespace, "faults", None) or [])
            items.append((kind, values if isinstance(values, str) else ""))
            namespace.faults = items
    return Ordered


def add_parser(sub) -> None:
    p = sub.add_parser("fault", help="inject faults into a bag (recorded in its metadata)",
                       description=__doc__.splitlines()[0])
    p.add_argument("input", help="input bag (ROS 1 .bag or rosbag2 folder)")
    p.add_argument("-o", "--output", required=True, help="output rosbag2 MCAP bag (replaced atomically)")
    for opt, kind in OPTIONS.items():
        nargs = "?" if kind == "competing-tf" else None
        p.add_argument(opt, action=_ordered(kind), nargs=nargs, dest="faults", metavar="SPEC",
                       help=FAULTS[kind].help)
    p.add_argument("--fault", action=_ordered(None), dest="faults", metavar="'KIND KEY=VALUE ...'",
                   help="any fault in the spec form, e.g. 'outliers topic=imu rate=2 size=1 seed=7'")
    p.add_argument("--seed", type=int, default=None, help="seed for random faults that do not name their own")
    p.add_argument("--force", action="store_true", help="replace an existing output that is not a bag")
    p.set_defaults(func=run, faults=[])


def run(args) -> int:
    if not args.faults:
        raise GraphfuseError("no fault given; e.g. --time-offset imu=+0.100 (see graphfuse fault --help)")
    faults = []
    for k, (kind, value) in enumerate(args.faults):
        seed = None if args.seed is None else args.seed + k
        faults.append(parse_fault_spec(value, where="--fault", seed=seed) if kind is None
                      else parse_fault_option(kind, value, seed=seed))
    guard_outputs([Path(args.output)], [args.input], args.force)
    rec = read_bag(args.input)
    for f in faults:
        rec = f.apply(rec)
    bar = Progress(f"writing {args.output}", 1)
    path = write_bag(rec, args.output, progress=bar)
    bar.close()
    for entry in rec.metadata["faults"][-len(faults):]:
        effect = entry.get("effect") or {}
        params = " ".join(f"{k}={v}" for k, v in entry.items() if k not in ("kind", "effect"))
        print(f"  {entry['kind']}: {params}" + (f"  ({', '.join(f'{k} {v}' for k, v in effect.items())})"
                                               if effect else ""), file=sys.stderr)
    print(f"wrote {path}: {len(faults)} fault(s) applied to {args.input}", file=sys.stderr)
    return 0
