"""A checker rule: the function that adds findings, and what it declares about itself (its name, the codes it
can emit, what it measures, the thresholds it reads). graphfuse.contracts.checker lists the rules in order."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Rule:
    name: str
    codes: tuple[str, ...]              # every Finding code the rule can add
    measures: str                       # one line: what it looks at and what it concludes
    run: Callable                       # run(ctx) once, or run(ctx, topic) per input topic
    limits: tuple[str, ...] = ()        # the CheckLimits fields it reads
    physical: tuple[tuple[str, str], ...] = ()   # (graphfuse.limits.PHYSICAL field, unit) it reads
    per_topic: bool = False             # run once per input topic, in bag order
    types: tuple[str, ...] | None = None  # per_topic: only topics of these message types (None: every type)
    on_empty: bool = False              # per_topic: also on a topic without messages
    needs_config: bool = False          # run only with robot_localization parameters
    gate: bool = False                  # run returns False when nothing is left to check: the check ends

    def __call__(self, *args):
        return self.run(*args)


def rule(name: str, codes: tuple[str, ...], measures: str, **declared) -> Callable[[Callable], Rule]:
    """Decorator: `@rule("stamps", ("stamps",), "rate, jitter and lag of header stamps", limits=(...))`."""
    def wrap(fn: Callable) -> Rule:
        return Rule(name, tuple(codes), measures, fn, **declared)
    return wrap
