"""Console output shared by the commands: one rich console, a progress bar helper."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

from rich.console import Console

console = Console(stderr=True, highlight=False)


@contextlib.contextmanager
def progress_bar(label: str, *, enabled: bool = True) -> Iterator[Callable[[float, float], None]]:
    """A progress bar over seconds of data; yields ``update(done_s, total_s)`` (0: open-ended)."""
    if not enabled:
        yield lambda done, total: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn(f"{label}"),
        BarColumn(),
        TextColumn("{task.fields[done]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as progress:
        task = progress.add_task(label, total=None, done="")

        def update(done_s: float, total_s: float) -> None:
            done = f"{done_s:.1f}/{total_s:.0f} s" if total_s else f"{done_s:.1f} s"
            progress.update(task, completed=done_s, total=total_s or None, done=done)

        yield update


@contextlib.contextmanager
def task_progress(*, enabled: bool = True) -> Iterator[Callable[[str, float, float], None]]:
    """Progress bars for several named tasks; yields ``update(task, done, total)``, which adds
    a bar the first time it sees a task."""
    if not enabled:
        yield lambda task, done, total: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as progress:
        tasks: dict[str, int] = {}

        def update(name: str, done: float, total: float) -> None:
            if name not in tasks:
                tasks[name] = progress.add_task(name, total=total or None)
            progress.update(tasks[name], completed=done, total=total or None)

        yield update
