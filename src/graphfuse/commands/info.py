"""graphfuse info BAG: topics, types, counts, rates, duration and frames of any bag."""
from __future__ import annotations

import json

import numpy as np

from graphfuse.io.bag import read_bag
from graphfuse.io.messages import GROUPED
from graphfuse.progress import Progress
from graphfuse.recording import Recording


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="summarise a bag: topics, types, counts, rates, duration, frames")
    p.add_argument("bag")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def summarise(rec: Recording) -> dict:
    topics = []
    for name, t in sorted(rec.topics.items()):
        n_msgs = len(np.unique(t["msg_index"])) if t.msgtype in GROUPED else len(t)
        span = (t.recv.max() - t.recv.min()) / 1e9 if len(t) > 1 else 0.0
        frames = sorted(set(t.frame_id.tolist()))
        entry = {"topic": name, "type": t.msgtype, "count": int(n_msgs),
                 "rate_hz": round((n_msgs - 1) / span, 3) if span > 0 else None, "frames": frames}
        if "child_frame_id" in t.data:
            entry["child_frames"] = sorted(set(t["child_frame_id"].tolist()))
        topics.append(entry)
    tf = rec.static_tf(skip_broken=True)          # info describes the bag; `check` names a broken transform
    return {"duration_s": round((rec.end_ns - rec.start_ns) / 1e9, 3), "start_ns": rec.start_ns,
            "topics": topics, "static_tf": [f"{p} -> {c}" for p, c in sorted(tf.edges)],
            "unused": rec.unused, "metadata": {k: v for k, v in rec.metadata.items() if k != "scenario"}}


def run(args) -> int:
    bar = Progress(f"reading {args.bag}", 1)
    rec = read_bag(args.bag, progress=bar)
    bar.close()
    s = summarise(rec)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"bag:       {args.bag}")
    print(f"duration:  {s['duration_s']:.3f} s")
    for k, v in s["metadata"].items():
        print(f"{k + ':':<10} {v}")
    print(f"{'topic':<32} {'type':<44} {'count':>7} {'rate':>9}  frames")
    for t in s["topics"]:
        rate = f"{t['rate_hz']:.2f}Hz" if t["rate_hz"] else "-"
        frames = ",".join(t["frames"]) + (" -> " + ",".join(t["child_frames"]) if "child_frames" in t else "")
        print(f"{t['topic']:<32} {t['type']:<44} {t['count']:>7} {rate:>9}  {frames}")
    print("static TF: " + ("; ".join(s["static_tf"]) or "none"))
    for line in s["unused"]:
        print(f"not used:  {line}")
    return 0
