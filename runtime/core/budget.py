"""A time budget for one frame: the localizer stops starting work once it is spent.

    deadline = Deadline(150.0)            # milliseconds from now; None or 0: no budget
    deadline.check("depth-only fallback") # raises BudgetExceeded once the budget is spent

Each stage asks before it starts (and the long depth-only fallback before each of its rounds),
so a frame ends at most one step past its budget: "not localized (budget)" rather than late.
"""
from __future__ import annotations

import math
import time


class BudgetExceeded(Exception):
    """The frame's budget was spent before ``stage`` could start (not an error of the input)."""

    def __init__(self, stage: str, spent_ms: float, budget_ms: float):
        super().__init__(f"budget ({budget_ms:.0f} ms) spent after {spent_ms:.0f} ms, before {stage}")
        self.stage, self.spent_ms, self.budget_ms = stage, spent_ms, budget_ms


class Deadline:
    """``budget_ms`` from ``start`` (a ``time.perf_counter()`` value; None: now)."""

    def __init__(self, budget_ms: float | None, start: float | None = None):
        self.start = time.perf_counter() if start is None else float(start)
        self.budget_ms = float(budget_ms) if budget_ms else math.inf

    @property
    def spent_ms(self) -> float:
        return (time.perf_counter() - self.start) * 1e3

    def passed(self) -> bool:
        return self.spent_ms >= self.budget_ms

    def check(self, stage: str) -> None:
        """Raise ``BudgetExceeded`` when the budget is spent (``stage``: what would start next)."""
        spent = self.spent_ms
        if spent >= self.budget_ms:
            raise BudgetExceeded(stage, spent, self.budget_ms)


NO_DEADLINE = Deadline(None, 0.0)
