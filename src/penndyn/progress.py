"""One progress interface for long work: simulate, train, search, nas-bench and latency.

Every long function takes ``progress``: ``False`` (silent, the default), ``True`` (tqdm
bars on stderr) or any callable that takes a ``ProgressEvent`` (a ``Progress``). The
callable gets one event per step (an integrated stretch, an epoch, a trial, a measured
target) and a last one whose ``state`` is ``"done"`` or, when the work raised,
``"stopped"``. What a step produced (the trial's record, the epoch's losses, the
target's row) is in ``event.info``; the keys each task sends are listed where it is
documented (``simulate``, ``train``, ``search``, ``build_table``, ``compare_methods``,
``measure_targets``, ``fit_latency_models``).

    def show(event):
        if event.state == "running":
            print(f"{event.task}: {event.done:g}/{event.total:g} {event.unit}")

    penndyn.train.train(data, config, progress=show)
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar, runtime_checkable

from penndyn.errors import PenndynError

T = TypeVar("T")


@dataclass(frozen=True)
class ProgressEvent:
    """Where a long task stands.

    task: what runs ("simulate robot-a", "train tspenn (gravity)", "search", ...).
    done, total: how far it is, in ``unit`` (total None where it is not known).
    info: what the last step produced (see the task's documentation).
    state: ``running``, ``done`` (the task ended) or ``stopped`` (it raised).
    """

    task: str
    done: float
    total: float | None
    unit: str
    info: Mapping[str, Any] = field(default_factory=dict)
    state: str = "running"


@runtime_checkable
class Progress(Protocol):
    """Anything that takes a ``ProgressEvent``."""

    def __call__(self, event: ProgressEvent) -> None: ...


class NoProgress:
    """Says nothing."""

    def __call__(self, event: ProgressEvent) -> None:
        return None


class TqdmProgress:
    """One tqdm bar per task on stderr, closed when the task ends; the numbers and short
    strings of ``info`` are shown after the bar."""

    def __init__(self, leave: bool = False):
        self.leave = leave
        self._bars: dict[str, Any] = {}

    def __call__(self, event: ProgressEvent) -> None:
        from tqdm.auto import tqdm  # noqa: PLC0415 (a silent run never imports it)

        bar = self._bars.get(event.task)
        if bar is None:
            bar = tqdm(total=event.total, desc=event.task, unit=event.unit, leave=self.leave)
            self._bars[event.task] = bar
        bar.n = event.done
        shown = {k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in event.info.items()
                 if isinstance(v, int | float | str) and not isinstance(v, bool)
                 and len(str(v)) <= 24}
        bar.set_postfix(shown, refresh=False)
        bar.refresh()
        if event.state != "running":
            bar.close()
            del self._bars[event.task]


def as_progress(progress: bool | Progress | None) -> Progress:
    """The ``Progress`` a ``progress`` argument asks for (see the module docstring)."""
    if progress is None or progress is False:
        return NoProgress()
    if progress is True:
        return TqdmProgress()
    if callable(progress):
        return progress
    raise PenndynError(f"progress must be True, False or a callable taking a ProgressEvent, "
                       f"got {progress!r}")


class Task:
    """The events of one task: ``step(done, **info)`` per step, and the last event on
    leaving the ``with`` block (``done``, or ``stopped`` if it raised).

        with Task(progress, "simulate robot-a", total=20.0, unit="sim s") as task:
            task.step(5.0)
    """

    def __init__(self, progress: bool | Progress | None, name: str, total: float | None,
                 unit: str):
        self.meter = as_progress(progress)
        self.name, self.total, self.unit = name, total, unit
        self.done = 0.0

    def step(self, done: float, **info: Any) -> None:
        self.done = done
        self.meter(ProgressEvent(self.name, done, self.total, self.unit, info))

    def __enter__(self) -> Task:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        self.meter(ProgressEvent(self.name, self.done, self.total, self.unit, {},
                                 "done" if kind is None else "stopped"))


def track(items: Iterable[T], progress: bool | Progress | None, name: str,
          unit: str = "item") -> Iterator[T]:
    """The items of ``items`` (a sized collection), one ``Task`` step after each."""
    items = list(items)
    with Task(progress, name, len(items), unit) as task:
        for i, item in enumerate(items):
            yield item
            task.step(i + 1)
