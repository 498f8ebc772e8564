"""Rich progress bars for an attached scheduler (`--wait`): one per running run, one for evaluations."""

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
