"""graphfuse evaluate LOG.npz --reference FILE [--topic TOPIC] [--json OUT]: score one estimate (an EstimateLog
written by `graphfuse estimate -o`) against the user's own reference: a TUM file, or a bag and one of its pose
topics (nav_msgs/Odometry, geometry_msgs/PoseWithCovarianceStamped). The same metrics as a study's jobs
(graphfuse.metrics.evaluate): ATE, ATE after SE(2) alignment, RPE, heading, NEES and sigma coverage (on the
estimate's own covariance: a TUM reference has none), NIS per sensor."""
from __future__ import annotations

import math
from pathlib import Path

from graphfuse.errors import GraphfuseError

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="score an estimate log against your own reference (TUM file or bag topic)")
    p.add_argument("log", help="EstimateLog .npz (written by graphfuse estimate -o)")
    p.add_argument("--reference", required=True, metavar="FILE",
                   help="reference trajectory: a TUM file (stamp x y z qx qy qz qw), or a bag with --topic")
    p.add_argument("--topic", default=None, help="the reference's pose topic when --reference is a bag")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the metrics as JSON to OUT")
    p.add_argument("--max-gap", type=float, default=0.5, metavar="S",
                   help="longest estimate gap interpolated across, s (default 0.5)")
    p.set_defaults(func=run)


def load_log(path: str):
    from graphfuse.estimate_log import EstimateLog

    p = Path(path)
    if not p.is_file():
        raise GraphfuseError(f"{path}: no such estimate log" + (" (a folder)" if p.is_dir() else ""))
    import zipfile
    if not zipfile.is_zipfile(p):
        raise GraphfuseError(f"{path}: not an EstimateLog .npz (written by graphfuse estimate -o): not a numpy "
                             f".npz archive")
    try:
        log = EstimateLog.load(p)
    except KeyError as e:
        raise GraphfuseError(f"{path}: not an EstimateLog .npz (written by graphfuse estimate -o): no {e} "
                             f"array") from None
    except Exception as e:
        raise GraphfuseError(f"{path}: not an EstimateLog .npz (written by graphfuse estimate -o): "
                             f"{type(e).__name__}: {e}") from None
    if len(log.states) == 0:
        raise GraphfuseError(f"{path}: the estimate log has no states")
    return log


def is_bag(path: Path) -> bool:
    return path.is_dir() or path.suffix.lower() in BAG_SUFFIXES


def load_reference(path: str, topic: str | None):
    from graphfuse.io.reference import pose_topics, truth_from_tum, truth_from_topic

    p = Path(path)
    if not p.exists():
        raise GraphfuseError(f"{path}: no such reference file")
    if is_bag(p):
        from graphfuse.io.bag import read_bag
        rec = read_bag(p)
        if not topic:
            raise GraphfuseError(f"{path}: a bag reference needs --topic (topics with poses: "
                                 f"{', '.join(pose_topics(rec)) or 'none'})")
        return truth_from_topic(rec, topic, str(path)), f"{path} {topic}"
    if topic:
        raise GraphfuseError(f"--topic {topic}: applies to a bag reference; {path} is read as a TUM file")
    return truth_from_tum(p), str(path)


def _span(t) -> str:
    return f"{t[0] * 1e-9:.3f} to {t[-1] * 1e-9:.3f} s"


def _f(v, fmt="{:.4f}") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def table_lines(m, name: str) -> list[str]:
    rows = []
    for which, tm in (("online", m.online), ("smoothed", m.smoothed)):
        if tm is None or tm.ate is None:
            continue
        rows.append((which, tm))
    out = [f"{'':<26}" + "".join(f"{w:>12}" for w, _ in rows)]

    def line(label, get, fmt="{:.4f}"):
        cells = []
        for _, tm in rows:
            try:
                v = get(tm)
            except AttributeError:
                v = None
            cells.append(f"{_f(v, fmt):>12}")
        out.append(f"{label:<26}" + "".join(cells))

    line("samples", lambda t: t.association.n_used, "{:d}")
    line("ATE rmse m", lambda t: t.ate.rmse)
    line("ATE SE(2) rmse m", lambda t: t.ate_se2.rmse)
    line("ATE max m", lambda t: t.ate.max)
    line("RPE trans rmse m", lambda t: t.rpe.trans_rmse)
    line("heading rmse deg", lambda t: math.degrees(t.heading.rmse), "{:.3f}")
    line("heading final deg", lambda t: math.degrees(t.heading.final), "{:+.3f}")
    line("NEES mean (3 honest)", lambda t: t.nees.mean, "{:.2f}")
    line("NEES in band", lambda t: 100 * t.nees.fraction_in_band, "{:.0f}%")
    line("2-sigma coverage", lambda t: 100 * t.coverage.mahalanobis[2], "{:.0f}%")
    if m.nis:
        out.append("")
        out.append(f"{'NIS per sensor':<36}{'n':>7}{'mean':>10}{'in band':>9}{'accepted':>10}")
        for sensor, s in sorted(m.nis.items()):
            out.append(f"{sensor:<36}{s.n:>7d}{_f(s.mean, '{:.2f}'):>10}{_f(100 * s.fraction_in_band, '{:.0f}%'):>9}"
                       f"{_f(100 * s.accepted_fraction, '{:.0f}%'):>10}")
    return out


def run(args) -> int:
    from graphfuse.atomic import atomic_write_text
    from graphfuse.metrics import EvaluationOptions, evaluate

    if not (args.max_gap > 0 and math.isfinite(args.max_gap)):
        raise GraphfuseError(f"--max-gap: expected a finite number > 0, found {args.max_gap}")
    log = load_log(args.log)
    truth, what = load_reference(args.reference, args.topic)
    m = evaluate(log, truth, EvaluationOptions(max_gap_s=args.max_gap))
    if m.online.association.n_used == 0:
        raise GraphfuseError(f"{args.log} and {what}: no time overlap: the estimate spans {_span(log.states.t)}, "
                             f"the reference {_span(truth.t)} (header stamps)")
    if args.json:
        out = Path(args.json)
        for src in (args.log, args.reference):
            if out.exists() and Path(src).exists() and out.resolve() == Path(src).resolve():
                raise GraphfuseError(f"--json {args.json}: is an input; expected a new file")
        if out.is_dir():
            raise GraphfuseError(f"--json {args.json}: is a folder; expected a file name")
        atomic_write_text(out, m.to_json() + "\n")
    print(f"{log.estimator} ({args.log}) against {what}")
    if "frame" in m.skipped:
        print(f"note: {m.skipped['frame']}")
    thin = log.meta.get("thinned")
    if thin:        # a study job's plotting log: its metrics.json has the numbers from every state
        print(f"note: this log keeps {thin['states'][1]} of {thin['states'][0]} states (a study's plotting log): "
              f"the figures are close, not equal, to the job's metrics.json; the full-rate trajectory is its "
              f"trajectory.tum")
    for line in table_lines(m, log.estimator):
        print(line)
    if args.json:
        print(f"wrote {args.json}")
    return 0
