"""TensorBoard event files of an experiment's runs, written by its scheduler as it records them.

A by-product, never read back: the database is the record, written under the scheduler's lease. Every
scheduler runs a `TensorBoardHook` (`registry.standard_hooks`) over `<log dir>/tb/<experiment>/`, one
folder per run named by its configuration label, seed and id (`ppo_clip=0.1_seed=0__run3`), so that
`tensorboard --logdir orch-logs/tb` shows one curve per run:

- `train/<metric>`, x = iteration: each metric of the iteration's `train_metrics` row (its columns and
  `extra_json`: train_return, the losses, entropy, approx_kl, explained_variance, steps_per_s, ...) and
  `timesteps`; `adversary/<metric>` the same for the RARL family's adversary update;
- `eval/<target>`, x = snapshot iteration: the mean return of the experiment's own evaluation of the
  snapshot on the target; `<purpose>/<target>` that of a requested one (`validation`, `heldout`, ...);
- `env_steps/<tag>`, x = env steps: the returns above (`env_steps/train/train_return`,
  `env_steps/eval/<target>`, ...).

The `env_steps/` series are in the run folder's `env_steps/` subfolder: a run trained again from a
snapshot (after a failure, `orch resume`) first writes TensorBoard's restart marker, which hides the
folder's earlier events from its step on, whatever their tag; so each folder keeps to one unit of step.
Writing never stops training: the first error (an unwritable folder, a full disk)
is logged once, and the hook writes nothing more in this scheduler.
"""

from __future__ import annotations

import logging
import re
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from db.models import PROTOCOL, Role
from orchestrator.scheduler.event_file import EventFile
from orchestrator.scheduler.hooks import BaseHook, EvaluationRecord, IterationRecord, SchedulerControl

log = logging.getLogger("orch.scheduler")

RUN_SUFFIX = "__run"
"""a run folder's name ends with it and the run id: how a later scheduler finds the folder again"""
MAX_LABEL_CHARS = 120
MAX_OPEN_RUNS = 16
"""runs whose event files are kept open at once (least recently written closed first; writing to it
again opens new ones)"""
ENV_STEPS = "env_steps"
_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]+")


def run_folder_name(label: str, run_id: int) -> str:
    """A run's folder: its label with anything but letters, digits and `. _ = + -` made `_`, then its id
    ("ppo clip=0.1 seed=0", 3 -> "ppo_clip=0.1_seed=0__run3")."""
    safe = _UNSAFE.sub("_", label).strip("._-")[:MAX_LABEL_CHARS]
    return f"{safe or 'run'}{RUN_SUFFIX}{run_id}"


def phase_group(phase: str) -> str:
    """The tag group of a training phase: "train" for the protagonist's, else the phase's name."""
    return "train" if phase == Role.PROTAGONIST.value else phase


def evaluation_group(purpose: str) -> str:
    """The tag group of an evaluation: "eval" for the experiment's own, else the request's purpose."""
    return "eval" if purpose == PROTOCOL else purpose


class RunFiles:
    """A run's open event files: its series by iteration in its folder, by env steps in the folder's
    `env_steps/` subfolder."""

    def __init__(self, folder: Path) -> None:
        self.by_iteration = EventFile(folder)
        self.by_env_steps = EventFile(folder / ENV_STEPS)

    def restart_at(self, iteration: int, timesteps: int) -> None:
        """Hide what was written of the run from this iteration (these env steps) on."""
        self.by_iteration.restart_at(iteration)
        self.by_env_steps.restart_at(timesteps)

    def flush(self) -> None:
        self.by_iteration.flush()
        self.by_env_steps.flush()

    def close(self) -> None:
        self.by_iteration.close()
        self.by_env_steps.close()


class TensorBoardHook(BaseHook):
    """Writes what the scheduler records, as it is committed, into `directory` (the experiment's
    folder of run folders). See the module docstring."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.failed: str | None = None
        """why the hook stopped writing, once it has"""
        self._files: OrderedDict[int, RunFiles] = OrderedDict()
        """the open event files of each run, least recently written first"""
        self._dirty: set[int] = set()
        self._folders: dict[int, Path] = {}
        self._last: dict[int, tuple[int, set[str]]] = {}
        """per run: the last iteration written and the phases of it written"""

    # --- the hook protocol ----------------------------------------------------------------------
    def on_iterations(self, ctl: SchedulerControl, records: Sequence[IterationRecord]) -> None:
        if self.failed is not None:
            return
        with self._guard():
            for r in records:
                files = self._files_of(ctl, r.run_id)
                if self._trained_again(r):
                    files.restart_at(r.iteration, r.timesteps)
                group = phase_group(r.phase)
                values = {f"{group}/{k}": v for k, v in r.metrics.items() if v is not None}
                files.by_iteration.scalars(r.iteration, {**values, f"{group}/timesteps": float(r.timesteps)})
                train_return = r.metrics.get("train_return")
                if train_return is not None:
                    files.by_env_steps.scalars(
                        r.timesteps, {f"{ENV_STEPS}/{group}/train_return": train_return}
                    )

    def on_evaluation(self, ctl: SchedulerControl, record: EvaluationRecord) -> None:
        if self.failed is not None or record.mean_return is None:  # failed or not finite: nothing to plot
            return
        with self._guard():
            files = self._files_of(ctl, record.run_id)
            tag = f"{evaluation_group(record.purpose)}/{record.target}"
            files.by_iteration.scalars(record.iteration, {tag: record.mean_return})
            if record.timesteps is not None:
                files.by_env_steps.scalars(record.timesteps, {f"{ENV_STEPS}/{tag}": record.mean_return})

    def on_tick(self, ctl: SchedulerControl) -> None:
        """Flush what the pass wrote: once a pass, so that TensorBoard sees it while the runs train."""
        if self.failed is not None or not self._dirty:
            return
        with self._guard():
            for run_id in sorted(self._dirty):
                self._files[run_id].flush()
            self._dirty.clear()

    def on_stop(self, ctl: SchedulerControl) -> None:
        if self.failed is not None:
            return
        with self._guard():
            while self._files:
                self._files.popitem(last=False)[1].close()
            self._dirty.clear()

    # --- the work -------------------------------------------------------------------------------
    @contextmanager
    def _guard(self) -> Iterator[None]:
        """Any error while writing is logged once and ends the writing: training goes on without it."""
        try:
            yield
        except Exception as exc:  # whatever it is, it must not reach the scheduler's loop
            self.failed = f"{type(exc).__name__}: {exc}"
            log.warning(
                "TensorBoard event files under %s are not written from here on (%s); training goes on",
                self.directory,
                self.failed,
            )
            self._close_quietly()

    def _close_quietly(self) -> None:
        for files in self._files.values():
            for file in (files.by_iteration, files.by_env_steps):
                try:
                    file.close()
                except Exception:  # the first error has been logged; these only repeat it
                    pass
        self._files.clear()
        self._dirty.clear()

    def _files_of(self, ctl: SchedulerControl, run_id: int) -> RunFiles:
        """The run's open event files (opened, and the least recently written run's closed, if need
        be), marked as written to."""
        files = self._files.pop(run_id, None)
        if files is None:
            files = RunFiles(self._folder(ctl, run_id))
            while len(self._files) >= MAX_OPEN_RUNS:
                oldest, closing = self._files.popitem(last=False)
                self._dirty.discard(oldest)
                closing.close()
        self._files[run_id] = files
        self._dirty.add(run_id)
        return files

    def _folder(self, ctl: SchedulerControl, run_id: int) -> Path:
        """The run's folder: the one an earlier scheduler wrote, else one named by the run's label now
        (a label may change as runs are added: the folder keeps its first name)."""
        folder = self._folders.get(run_id)
        if folder is None:
            earlier = sorted(p for p in self.directory.glob(f"*{RUN_SUFFIX}{run_id}") if p.is_dir())
            folder = (
                earlier[0] if earlier else self.directory / run_folder_name(ctl.run_label(run_id), run_id)
            )
            self._folders[run_id] = folder
        return folder

    def _trained_again(self, record: IterationRecord) -> bool:
        """Whether the run's training (re)starts at this record: the first this scheduler writes of the
        run, or one that is not after the last written (a phase of an iteration written already)."""
        last = self._last.get(record.run_id)
        again = (
            last is None
            or record.iteration < last[0]
            or (record.iteration == last[0] and record.phase in last[1])
        )
        if last is None or record.iteration != last[0] or again:
            self._last[record.run_id] = (record.iteration, {record.phase})
        else:
            last[1].add(record.phase)
        return again
