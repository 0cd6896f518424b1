"""What a reader found, repaired or skipped: counted and kept with positions, never silent."""
from __future__ import annotations

from dataclasses import dataclass, field

MAX_POSITIONS = 20  # positions kept per finding; the count is always complete


@dataclass
class Finding:
    """One kind of problem in one stream: how often, and where (the first positions:
    ints are file line numbers, strings name frames)."""

    stream: str
    kind: str
    count: int = 0
    positions: list = field(default_factory=list)
    detail: str = ""

    def add(self, position, n: int = 1) -> None:
        self.count += n
        if len(self.positions) < MAX_POSITIONS:
            self.positions.append(position)

    def describe(self) -> str:
        where = ", ".join(f"line {p}" if isinstance(p, int) else str(p) for p in self.positions)
        more = " …" if self.count > len(self.positions) else ""
        text = f"{self.stream}: {self.count} {self.kind}"
        if self.detail:
            text += f" ({self.detail})"
        if where:
            text += f" at {where}{more}"
        return text


@dataclass
class ReadReport:
    """All findings of reading one recording, keyed by (stream, kind)."""

    findings: dict = field(default_factory=dict)

    def finding(self, stream: str, kind: str, detail: str = "") -> Finding:
        key = (stream, kind)
        if key not in self.findings:
            self.findings[key] = Finding(stream, kind, detail=detail)
        return self.findings[key]

    def add(self, stream: str, kind: str, position, n: int = 1, detail: str = "") -> None:
        self.finding(stream, kind, detail).add(position, n)

    def count(self, stream: str, kind: str) -> int:
        f = self.findings.get((stream, kind))
        return 0 if f is None else f.count

    def merge(self, other: "ReadReport") -> None:
        for (stream, kind), f in other.findings.items():
            mine = self.finding(stream, kind, f.detail)
            mine.count += f.count
            mine.positions.extend(f.positions[: max(0, MAX_POSITIONS - len(mine.positions))])

    def lines(self) -> list[str]:
        return [f.describe() for f in self.findings.values() if f.count]

    def to_dict(self) -> list[dict]:
        return [
            {"stream": f.stream, "kind": f.kind, "count": f.count, "positions": f.positions, "detail": f.detail}
            for f in self.findings.values() if f.count
        ]
