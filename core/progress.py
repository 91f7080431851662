"""Progress events for long computations written as generators.

A long computation is a generator that yields :class:`Progress` (and, in the pipeline,
stage results) and *returns* its final result. Drive it with ``result = yield from gen``
inside another generator, or with :func:`run_to_end` from plain code. A caller cancels by
simply not resuming it (``gen.close()``), so cancellation happens between steps.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Progress:
    """``stage`` (e.g. "rigid"), ``fraction`` of that stage done in [0, 1], a message."""

    stage: str
    fraction: float
    message: str = ""


def run_to_end(gen: Generator[Any, None, Any], on_event: Callable[[Any], None] | None = None) -> Any:
    """Exhaust ``gen``, passing every yielded item to ``on_event``; return its return value."""
    while True:
        try:
            item = next(gen)
        except StopIteration as stop:
            return stop.value
        if on_event is not None:
            on_event(item)
