"""graphfuse simulate SCENARIO -o OUT.mcap: run a scenario and write it as a rosbag2 MCAP bag."""
from __future__ import annotations

import sys
from pathlib import Path

from graphfuse.atomic import guard_outputs
from graphfuse.io.bag import write_bag
from graphfuse.progress import Progress
from graphfuse.sim import load_scenario, simulate


def add_parser(sub) -> None:
    from graphfuse.study import toml_names
    p = sub.add_parser("simulate", help="simulate a scenario into a rosbag2 MCAP bag")
    p.add_argument("scenario", help="scenario TOML file or name (" + ", ".join(toml_names("scenario")) + ")")
    p.add_argument("-o", "--output", required=True, help="output bag (a rosbag2 folder, e.g. out.mcap)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--force", action="store_true", help="replace an existing output that is not a bag")
    p.set_defaults(func=run)


def run(args) -> int:
    from graphfuse.study import named_toml
    scenario = named_toml(args.scenario, "scenario")
    guard_outputs([Path(args.output)], [str(scenario)], args.force)
    sc = load_scenario(scenario)
    rec = simulate(sc, seed=args.seed)
    bar = Progress(f"writing {args.output}", 1)
    path = write_bag(rec, args.output, progress=bar)
    n = sum(len(t) for t in rec.topics.values())
    bar.close()
    print(f"wrote {path}: scenario {sc['name']}, seed {rec.metadata['seed']}, "
          f"{(rec.end_ns - rec.start_ns) / 1e9:.1f} s, {n} rows in {len(rec.topics)} topics", file=sys.stderr)
    return 0
