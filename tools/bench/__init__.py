"""Benchmarks behind `rcs bench NAME`: one module per benchmark, found by its file name (`NAME`
is the module's name with `-` for `_`), imported only when it runs.

Each module defines `NAME`, `DESCRIPTION`, `add_arguments(parser)` and `run(args) -> BenchResult`.
Targets are printed beside the figures, never asserted: a noisy machine must not fail a test.
Every target a benchmark states goes through `BenchResult.with_target(...)` (or `verdict()`), so
the table and the JSON say "met" or "not met" beside it in the same words everywhere.
"""

from __future__ import annotations

import importlib
import pkgutil
import platform
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np


def verdict(value: float, limit: float, *, at_most: bool = True) -> str:
    """ "met" or "not met": `value` against a target that is a ceiling (`at_most`) or a floor."""
    return "met" if (value <= limit if at_most else value >= limit) else "not met"


@dataclass(frozen=True)
class Target:
    name: str
    value: float
    limit: float
    unit: str = ""
    at_most: bool = True

    @property
    def verdict(self) -> str:
        return verdict(self.value, self.limit, at_most=self.at_most)

    def line(self) -> str:
        op = "≤" if self.at_most else "≥"
        return (
            f"target: {self.name} {op} {_num(self.limit)}{self.unit}: "
            f"{_num(self.value)}{self.unit} — {self.verdict}"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "value": self.value,
            "limit": self.limit,
            "unit": self.unit,
            "at_most": self.at_most,
            "met": self.verdict == "met",
        }


@dataclass
class BenchResult:
    name: str
    rows: list[dict[str, Any]]  # one dict per table row
    figures: dict[str, Any] = field(default_factory=dict)  # machine-readable summary
    notes: list[str] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)

    def with_target(
        self, name: str, value: float, limit: float, *, unit: str = "", at_most: bool = True
    ) -> BenchResult:
        """Add a target (printed with its verdict under the table, and in the JSON)."""
        self.targets.append(Target(name, float(value), float(limit), unit, at_most))
        return self

    def to_json(self) -> dict[str, Any]:
        return {
            "benchmark": self.name,
            "machine": machine(),
            "figures": self.figures,
            "rows": self.rows,
            "notes": self.notes,
            "targets": [t.to_json() for t in self.targets],
        }

    def table(self) -> str:
        if not self.rows:
            return "(no rows)"
        cols = list(self.rows[0])
        cells = [[_cell(r.get(c)) for c in cols] for r in self.rows]
        widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
        line = "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True))
        sep = "  ".join("-" * w for w in widths)
        body = ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
        return "\n".join([line, sep, *body, *self.notes, *(t.line() for t in self.targets)])


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _num(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 1000 else f"{v:.4g}"


def machine() -> dict[str, Any]:
    import os

    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    }


def percentiles(samples: list[float] | np.ndarray, scale: float = 1.0) -> dict[str, float]:
    a = np.asarray(samples, dtype=float) * scale
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def names() -> dict[str, str]:
    """Benchmark name → module name, read off the package's files (nothing is imported)."""
    return {info.name.replace("_", "-"): info.name for info in pkgutil.iter_modules(__path__)}


def load(name: str) -> ModuleType:
    """The module of benchmark `name` (one of `names()`)."""
    return importlib.import_module(f"{__name__}.{names()[name]}")


def discover() -> dict[str, ModuleType]:
    """Every benchmark, imported (for `rcs bench --help` and the tests)."""
    return {name: load(name) for name in names()}
