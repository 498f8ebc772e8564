"""What an attached scheduler (`--wait`) shows: on a terminal (or in a notebook) Rich progress bars, one
per running run and one for evaluations; in a log (stdout not a terminal) one line per event instead,
never cut to a width."""

from __future__ import annotations

from types import TracebackType

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


class RichDisplay:
    """Progress bars, redrawn in place: for a terminal or a notebook."""

    def __init__(self, console: Console) -> None:
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=False,
            # redrawing costs CPU the training jobs on this machine would use; bars move per iteration
            refresh_per_second=2,
        )
        self._runs: dict[int, TaskID] = {}
        self._evals: TaskID | None = None

    def __enter__(self) -> RichDisplay:
        self.progress.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.progress.stop()

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None:
        task = self._runs.get(run_id)
        if task is None:
            self._runs[run_id] = self.progress.add_task(f"run {run_id} {label}", total=total, completed=done)
        else:
            self.progress.reset(task, total=total, completed=done)

    def run_progress(self, run_id: int, done: int) -> None:
        if run_id in self._runs:
            self.progress.update(self._runs[run_id], completed=done)

    def run_ended(self, run_id: int, status: str) -> None:
        task = self._runs.get(run_id)
        if task is not None:
            desc = self.progress.tasks[task].description
            self.progress.update(task, description=f"{desc} ({status})")

    def evaluations(self, done: int, total: int) -> None:
        if self._evals is None:
            self._evals = self.progress.add_task("evaluations", total=max(total, 1), completed=done)
        else:
            self.progress.update(self._evals, total=max(total, done, 1), completed=done)

    def message(self, text: str) -> None:
        self.progress.console.print(text)


class LineDisplay:
    """Progress as plain lines, for output that is not a terminal (a log, a pipe): a line when a run
    starts, reaches each further tenth of its iterations and ends, when the evaluations done reach
    each further tenth of those known, and for each message."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self._runs: dict[int, tuple[str, int, int]] = {}
        """run id -> (its label, iterations in all, tenths already shown)"""
        self._eval_tenths = -1

    def __enter__(self) -> LineDisplay:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        return None

    def run_started(self, run_id: int, label: str, done: int, total: int) -> None:
        self._runs[run_id] = (label, total, tenths(done, total))
        self._line(f"run {run_id} {label}: started at iteration {done:,}/{total:,}")

    def run_progress(self, run_id: int, done: int) -> None:
        if run_id not in self._runs:
            return
        label, total, shown = self._runs[run_id]
        now = tenths(done, total)
        if now > shown:
            self._runs[run_id] = (label, total, now)
            self._line(f"run {run_id} {label}: iteration {done:,}/{total:,}")

    def run_ended(self, run_id: int, status: str) -> None:
        label = self._runs.pop(run_id, ("", 0, 0))[0]  # later progress of it is old news
        self._line(f"run {run_id} {label}: {status}" if label else f"run {run_id}: {status}")

    def evaluations(self, done: int, total: int) -> None:
        now = tenths(done, max(total, done))
        if total and now > self._eval_tenths:
            self._eval_tenths = now
            self._line(f"evaluations {done:,}/{max(total, done):,}")

    def message(self, text: str) -> None:
        self._line(text)

    def _line(self, text: str) -> None:
        self.console.print(text, markup=False, highlight=False, soft_wrap=True, emoji=False)


def tenths(done: int, total: int) -> int:
    """How many whole tenths of `total` `done` is (0..10); every step counts when total <= 10."""
    if total <= 0:
        return 0
    return min(10, done * 10 // total)


def display_for(console: Console) -> RichDisplay | LineDisplay:
    """Progress bars on a terminal or in a notebook, one line per event anywhere else."""
    if console.is_terminal or console.is_jupyter:
        return RichDisplay(console)
    return LineDisplay(console)
