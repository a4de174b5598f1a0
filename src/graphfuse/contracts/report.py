"""What the checker hands back: a CheckReport of Findings (level, topic, stable code, message, measured values)
plus per-topic statistics. No checking here."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from graphfuse.estimate_log import Level
from graphfuse.plain import to_plain

LEVELS = tuple(level.word for level in Level)        # ("ok", "warn", "error"): the estimators' Level, as words


@dataclass
class Finding:
    level: str          # "ok" | "warn" | "error": Level.word
    topic: str          # "" for the whole bag
    code: str           # stable, e.g. "time-offset", "gap", "tf-owners"
    message: str
    values: dict = field(default_factory=dict)


@dataclass
class CheckReport:
    source: str = ""
    findings: list[Finding] = field(default_factory=list)
    topics: dict[str, dict] = field(default_factory=dict)     # per-topic statistics (count, rate, jitter, ...)

    def add(self, level: str | Level, topic: str, code: str, message: str, **values) -> Finding:
        """One finding; `level` is a Level or its word."""
        word = level.word if isinstance(level, Level) else level
        if word not in LEVELS:
            raise ValueError(f"check level {level!r}: expected one of {', '.join(LEVELS)}")
        f = Finding(word, topic, code, message, to_plain(values))
        self.findings.append(f)
        return f

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "warn"]

    def find(self, code: str, topic: str | None = None) -> list[Finding]:
        return [f for f in self.findings if f.code == code and (topic is None or f.topic == topic)]

    def exit_code(self, strict: bool = False) -> int:
        """0 clean, 1 warnings (only with strict), 2 errors."""
        if self.errors:
            return 2
        return 1 if strict and self.warnings else 0

    def to_dict(self) -> dict:
        return {"source": self.source, "topics": self.topics, "findings": [asdict(f) for f in self.findings],
                "summary": {lvl: sum(f.level == lvl for f in self.findings) for lvl in LEVELS}}

