"""Rules on the TF tree: broken static transforms, a missing /tf_static, frames with two parents, and
transforms on /tf with more than one publisher (REP-105: one owner of odom -> base_link, the estimator)."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from graphfuse.contracts.rule import rule
from graphfuse.contracts.signals import TfOwner, tf_owners
from graphfuse.io.messages import TF
from graphfuse.recording import static_transform_problem
from graphfuse.transforms import quat_to_rpy, wrap_angle

if TYPE_CHECKING:
    from graphfuse.contracts.checker import _Context


@rule("tf-static", ("tf-static-broken",),
      "every /tf_static transform, in the words the estimators stop with (the context's tree skips them)")
def check_static_transforms(ctx: _Context) -> None:
    topic = ctx.rec.topics.get("/tf_static")
    if topic is None or topic.msgtype != TF:
        return
    for i in range(len(topic)):
        problem = static_transform_problem(topic, i)
        if problem:
            ctx.report.add("error", topic.name, "tf-static-broken", problem + ": every estimator stops on it")


@rule("tf-tree", ("tf-static-missing", "tf-two-parents", "tf-tree"),
      "the static and dynamic TF edges: a /tf_static present, every frame with one parent")
def check_tf_tree(ctx: _Context) -> None:
    rep = ctx.report
    edges = list(ctx.static.edges) + sorted(ctx.dynamic_edges)
    if "/tf_static" not in ctx.inputs:
        rep.add("warn", "/tf_static", "tf-static-missing", "the bag has no /tf_static: sensor frames other than "
                f"'{ctx.base}' cannot be placed on the robot")
    parents: dict[str, set[str]] = {}
    for p, c in edges:
        parents.setdefault(c, set()).add(p)
    for child, ps in sorted(parents.items()):
        if len(ps) > 1:
            rep.add("error", "/tf", "tf-two-parents",
                    f"frame '{child}' has {len(ps)} parents ({', '.join(sorted(ps))}): "
                    f"TF needs a tree", frame=child, parents=sorted(ps))
    if edges:
        rep.add("ok", "", "tf-tree", "TF edges: " + ", ".join(f"{p} -> {c}" for p, c in edges[:12]),
                edges=[list(e) for e in edges])


@rule("tf-ownership", ("tf-owners", "tf-owner-in-bag"),
      "publishers of each /tf parent -> child pair, told apart by the smooth trajectory each follows; odom -> base "
      "already in the bag competes with the estimator under test",
      limits=("tf_min_quaternion_norm", "tf_track_position_tolerance", "tf_track_yaw_tolerance",
              "tf_owner_min_share", "tf_owner_match_m"))
def check_tf_ownership(ctx: _Context) -> None:
    rep, lim = ctx.report, ctx.limits
    tf = ctx.inputs.get("/tf")
    if tf is None or tf.msgtype != TF or not len(tf):
        return
    odom_frame = getattr(ctx.rl, "odom_frame", "odom") if ctx.rl is not None else "odom"
    for parent, child in sorted(ctx.dynamic_edges):
        m = np.flatnonzero((tf.frame_id == parent) & (tf.data["child_frame_id"] == child))
        if m.size < 2:
            continue
        t = tf.stamp[m] * 1e-9
        xy = tf.data["translation"][m, :2]
        q = tf.data["rotation"][m]
        fin = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > lim.tf_min_quaternion_norm)
        yaw = np.full(m.size, np.nan)
        if fin.any():
            yaw[fin] = quat_to_rpy(q[fin])[:, 2]
        owners = tf_owners(t, xy, yaw, pos_tol=lim.tf_track_position_tolerance,
                           yaw_tol=lim.tf_track_yaw_tolerance, min_share=lim.tf_owner_min_share)
        described = [_describe_owner(ctx, o, t, xy, yaw, owners[0] if k else None) for k, o in enumerate(owners)]
        key = f"{parent} -> {child}"
        if len(owners) > 1:
            text = "; ".join(f"owner {k + 1}: {d['text']}" for k, d in enumerate(described))
            rep.add("error", "/tf", "tf-owners", f"{key} has {len(owners)} publishers (one owner allowed): {text}",
                    parent=parent, child=child, owners=[{k: v for k, v in d.items() if k != "text"} for d in described])
        elif parent == odom_frame and child == ctx.base and owners:
            rep.add("warn", "/tf", "tf-owner-in-bag",
                    f"{key} is already published in the bag ({described[0]['text']}); "
                    f"the estimator under test publishes it too, so disable one (e.g. the driver's enable_odom_tf)",
                    parent=parent, child=child, owners=[{k: v for k, v in described[0].items() if k != "text"}])


def _describe_owner(ctx: _Context, o: TfOwner, t, xy, yaw, first: TfOwner | None) -> dict:
    """One publisher in words and values: count, rate, time span, the odometry it repeats, its offset from
    owner 1."""
    rows = o.rows
    d = {"count": o.count, "rate_hz": o.rate_hz, "t0": ctx.bag_time(t[rows[0]] * 1e9),
         "t1": ctx.bag_time(t[rows[-1]] * 1e9)}
    parts = [f"{o.count} transforms at {o.rate_hz:.1f} Hz ({d['t0']:.1f}-{d['t1']:.1f} s)"]
    for od in ctx.odoms:            # which odometry does this publisher repeat?
        ot = od.t
        if len(ot) < 2 or not np.all(np.diff(ot) > 0):
            continue
        px = np.interp(t[rows], ot, od.data["position"][:, 0])
        py = np.interp(t[rows], ot, od.data["position"][:, 1])
        err = np.hypot(xy[rows, 0] - px, xy[rows, 1] - py)
        if np.all(np.isfinite(err)) and float(np.median(err)) < ctx.limits.tf_owner_match_m:
            d["matches"] = od.name
            parts.append(f"matches {od.name}")
            break
    if first is not None and first.count >= 2:
        f = first.rows
        tf_, order = t[f], np.argsort(t[f])
        ix = np.interp(t[rows], tf_[order], xy[f, 0][order])
        iy = np.interp(t[rows], tf_[order], xy[f, 1][order])
        iyaw = np.interp(t[rows], tf_[order], np.unwrap(np.nan_to_num(yaw[f]))[order])
        dpos = float(np.median(np.hypot(xy[rows, 0] - ix, xy[rows, 1] - iy)))
        dyaw = float(np.median(wrap_angle(yaw[rows] - iyaw)))
        d.update(offset_m=dpos, offset_yaw_rad=dyaw)
        parts.append(f"{dpos:.3f} m / {dyaw:+.3f} rad from owner 1")
    d["text"] = ", ".join(parts)
    return d
