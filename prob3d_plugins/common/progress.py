"""The one rich progress bar of prob3d's long jobs (as nerfstudio's ``ns-eval`` draws its own).

Every loop that shows progress (training the priors, rendering data sets and videos, evaluating, sampling) draws
this bar: an optional bold ``label``, the task's description (a status such as the current loss), the bar,
``n/N``, elapsed and remaining time. Rich draws nothing animated when stdout is not a terminal (a log file, a
test's captured output): it prints the finished bar at most once, so a job behaves the same with and without a
TTY. ``enabled=False`` draws nothing at all (the scripts' ``--no-progress``); ``transient=True`` removes the bar
when it is done (a bar inside a bar).
"""

from __future__ import annotations

from typing import Iterable, Iterator, Optional, TypeVar

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

__all__ = ["progress_bar", "track"]

T = TypeVar("T")


def progress_bar(enabled: bool = True, transient: bool = False, label: Optional[str] = None) -> Progress:
    """A rich :class:`~rich.progress.Progress`: ``label`` (bold, if given), description, bar, ``n/N``, elapsed and
    remaining time."""
    columns = [
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    if label:
        columns.insert(0, TextColumn(f"[bold]{label}"))
    return Progress(*columns, disable=not enabled, transient=transient)


def track(
    items: Iterable[T], description: str, total: Optional[int] = None, enabled: bool = True, transient: bool = False
) -> Iterator[T]:
    """Iterate ``items`` with a progress bar of ``total`` steps (default ``len(items)``)."""
    if total is None:
        total = len(items)  # type: ignore[arg-type]
    with progress_bar(enabled, transient) as bar:
        task = bar.add_task(description, total=total)
        for item in items:
            yield item
            bar.advance(task)
