"""Navigation metrics of a closed-loop mission: did the rover get where its estimator said it got?

A goal is *reached by belief* at the first control step at which the estimator's believed distance to it is within
the tolerance (the controller then moves on); it is *truly reached* when the TRUE distance at that moment is within
the tolerance too. An estimator that drifts believes it arrived where it did not: goals_believed > goals_reached.
The truth-driven run (the same mission steered on ground truth) is the upper bound: its time and path length are
the reference of `with_reference` (ratio = this run / the truth-driven run; > 1 is slower or longer).

Plain data (the metrics style): `navigation_result` builds the record from what the runner logged; `to_dict()` is
JSON-ready.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from graphfuse.metrics.records import _Record


@dataclass
class GoalOutcome(_Record):
    index: int
    goal: list[float]                     # x, y (map)
    reached_by_belief: bool = False
    t_s: float | None = None              # s since the start of the run, when the estimator believed it arrived
    believed_error_m: float | None = None
    true_error_m: float | None = None     # the true distance at that moment
    truly_reached: bool = False


@dataclass
class NavigationResult(_Record):
    estimator: str                        # "truth" for the truth-driven run
    tolerance_m: float
    goals: list[GoalOutcome] = field(default_factory=list)
    goals_total: int = 0
    goals_believed: int = 0               # reached by belief
    goals_reached: int = 0                # truly reached (when believed)
    success_rate: float = 0.0             # goals_reached / goals_total
    completed: bool = False               # every goal reached by belief
    final_goal_error_m: float = math.nan  # true distance from the rover at the end of the run to the last goal
    ended: str = ""                       # "goals", "time-limit" or "collision"
    collision: bool = False
    collision_t_s: float | None = None
    collision_position: list[float] | None = None
    collision_obstacle_point: list[float] | None = None
    time_s: float = math.nan              # driving time: from the end of the initial hold to the last belief
                                          # arrival (or to the end of the run when not completed)
    path_length_m: float = math.nan       # true path length over the same span
    run_time_s: float = math.nan          # the whole run (hold and final stop included)
    reference_time_s: float | None = None         # the truth-driven run's, when given
    reference_path_length_m: float | None = None
    time_ratio: float | None = None
    path_ratio: float | None = None

    def with_reference(self, reference: "NavigationResult") -> "NavigationResult":
        """This result with the truth-driven run's time and path length and the ratios to them (None when either
        run did not complete its mission: no upper bound, or nothing, to compare)."""
        if not reference.completed:
            return replace(self, reference_time_s=None, reference_path_length_m=None, time_ratio=None,
                           path_ratio=None)
        # A run that did not finish its mission (time limit, collision) has no time or path to compare: None.
        ratio = lambda a, b: (a / b) if (self.completed and math.isfinite(a) and b > 0) else None  # noqa: E731
        return replace(self, reference_time_s=reference.time_s, reference_path_length_m=reference.path_length_m,
                       time_ratio=ratio(self.time_s, reference.time_s),
                       path_ratio=ratio(self.path_length_m, reference.path_length_m))

    @classmethod
    def from_dict(cls, d: dict) -> "NavigationResult":
        """The record back from its to_dict() (a saved job's metrics.json)."""
        names = {f.name for f in fields(cls)}
        goals = [GoalOutcome(**g) for g in d.get("goals") or []]
        return cls(**{k: v for k, v in d.items() if k in names and k != "goals"}, goals=goals)

    def summary(self) -> str:
        text = (f"{self.estimator}: {self.goals_reached}/{self.goals_total} goals truly reached "
                f"({self.goals_believed} believed), final true goal error {self.final_goal_error_m:.3f} m, "
                f"ended by {self.ended}, {self.time_s:.1f} s, {self.path_length_m:.2f} m")
        if self.collision:
            text += f", collision at {self.collision_t_s:.2f} s at {[round(v, 3) for v in self.collision_position]}"
        if self.time_ratio is not None:
            text += f", x{self.time_ratio:.2f} time and x{self.path_ratio:.2f} path of the truth-driven run"
        return text


def navigation_result(estimator: str, goals: list, tolerance_m: float, arrivals: list[dict],
                      final_position, ended: str, collision=None, time_s: float = math.nan,
                      path_length_m: float = math.nan, run_time_s: float = math.nan) -> NavigationResult:
    """The record of one run. `arrivals`: per goal reached by belief, in order, {"index", "t_s", "believed_error_m",
    "true_error_m"}; `final_position`: the true x, y at the end; `collision`: an object with t_s, position,
    obstacle_point (or None)."""
    by_index = {a["index"]: a for a in arrivals}
    outcomes = []
    for i, g in enumerate(goals):
        a = by_index.get(i)
        if a is None:
            outcomes.append(GoalOutcome(i, [float(g[0]), float(g[1])]))
            continue
        outcomes.append(GoalOutcome(i, [float(g[0]), float(g[1])], True, float(a["t_s"]),
                                    float(a["believed_error_m"]), float(a["true_error_m"]),
                                    bool(a["true_error_m"] <= tolerance_m)))
    believed = sum(o.reached_by_belief for o in outcomes)
    reached = sum(o.truly_reached for o in outcomes)
    last = goals[-1]
    final = math.hypot(float(final_position[0]) - last[0], float(final_position[1]) - last[1])
    return NavigationResult(
        estimator, float(tolerance_m), outcomes, len(goals), believed, reached, reached / len(goals) if goals else 0.0,
        believed == len(goals), final, ended, collision is not None,
        None if collision is None else float(collision.t_s),
        None if collision is None else [float(v) for v in collision.position],
        None if collision is None else [float(v) for v in collision.obstacle_point],
        float(time_s), float(path_length_m), float(run_time_s))
