"""graphfuse simulate SCENARIO -o OUT.mcap: run a scenario and write it as a rosbag2 MCAP bag.

A route scenario is simulated open loop. A mission scenario ([mission] goals) is driven closed loop
(graphfuse.sim.closed_loop): on ground truth (the truth-driven run, the upper bound) by default, or with
`--estimator` on an estimator's belief: `module:attr` names a zero-argument factory of a StreamingEstimator (or
one), a registry name its streaming form (graphfuse.registry.stream_estimator)."""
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
    p.add_argument("--estimator", default="", metavar="NAME|MODULE:ATTR",
                   help="a mission scenario: steer on this streaming estimator's belief (default: on the truth)")
    p.set_defaults(func=run)


def stream_factory(spec: str):
    """A zero-argument factory of a StreamingEstimator from --estimator: MODULE:ATTR (a factory, a class, or one
    estimator object), or a registry name with a streaming form (the EKFs, AMCL)."""
    import importlib

    from graphfuse import registry
    from graphfuse.errors import GraphfuseError
    if ":" in spec:
        mod, _, attr = spec.partition(":")
        try:
            obj = getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError) as e:
            raise GraphfuseError(f"--estimator {spec}: cannot be loaded: {e}") from None
        if all(hasattr(obj, k) for k in ("start", "push", "belief", "finish")) and not isinstance(obj, type):
            return lambda: obj
        if not callable(obj):
            raise GraphfuseError(f"--estimator {spec}: neither a StreamingEstimator nor a factory of one")
        return obj
    from graphfuse.sim.closed_loop import RegistryStream
    est = registry.get(spec)                       # an unknown name is an error listing the estimators
    if not hasattr(est, "stream"):
        raise GraphfuseError(f"--estimator {spec}: the estimator has no streaming form (the EKFs, AMCL, smoother and "
                             f"smoother-fixed-lag have one); give MODULE:ATTR of a StreamingEstimator factory, or "
                             f"leave --estimator out to drive on the truth")
    config = est.load_config(None)
    return lambda: RegistryStream(spec, config)


def run(args) -> int:
    from graphfuse.study import named_toml
    scenario = named_toml(args.scenario, "scenario")
    guard_outputs([Path(args.output)], [str(scenario)], args.force)
    sc = load_scenario(scenario)
    from graphfuse.sim.scenario import has_mission
    result = None
    if has_mission(sc):
        from graphfuse.sim.closed_loop import drive_mission
        factory = stream_factory(args.estimator) if args.estimator else None
        rec, result = drive_mission(sc, seed=args.seed, estimator_stream_factory=factory,
                                    estimator_name=args.estimator)
    elif args.estimator:
        from graphfuse.errors import GraphfuseError
        raise GraphfuseError(f"--estimator: scenario {sc['name']} is a route (simulated open loop); only a [mission] "
                             f"scenario is driven on an estimator")
    else:
        rec = simulate(sc, seed=args.seed)
    bar = Progress(f"writing {args.output}", 1)
    path = write_bag(rec, args.output, progress=bar)
    n = sum(len(t) for t in rec.topics.values())
    bar.close()
    print(f"wrote {path}: scenario {sc['name']}, seed {rec.metadata['seed']}, "
          f"{(rec.end_ns - rec.start_ns) / 1e9:.1f} s, {n} rows in {len(rec.topics)} topics", file=sys.stderr)
    if result is not None:
        print(f"mission: {result.summary()}", file=sys.stderr)
    return 0
