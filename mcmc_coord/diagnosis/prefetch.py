"""The diagnosis's solves run in worker processes, the numbers unchanged.

Two kinds of task, each run by the same code on a forked copy of the trials:

- *ahead* (``solves``, ``value``): a solve the engine's serial pass will ask for (one effect's
  grid on one trial, the sparse strength fit). A solve's results go into that trial's memo
  (``TrialContext.simulation``), so the serial pass looks them up instead of solving; the sparse
  fit's result is returned whole.
- *a step's independent fits* (``map``): the pair search's fits of one step (the new pairs of the
  forward step or of a swap pass, one halving round's zooms), every one known before any is
  scored; they run at the same time and come back in the order asked, and the serial logic
  decides on them as before.

The numbers are the serial ones bit for bit because every batch is the batch the serial pass
would solve: the solver's round-off depends on which rows share a batch (BLAS tiles rows;
converged rows are gathered out), so batches are never merged or split here, only run at the
same time.

Workers are forked (they inherit the prepared trials without pickling them), on Linux only (macOS's
Accelerate BLAS is not fork-safe; Windows cannot fork); elsewhere, or with one worker, nothing runs
ahead and the serial pass solves everything.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor

_TARGETS: list | None = None  # the trials a forked worker reads (set before the pool forks)


def default_workers() -> int:
    """One worker per core this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _solves(fn: Callable, i: int, *args) -> dict:
    """In a worker: ``fn(targets, i, *args)`` for its solves on trial ``i``; returns them (memo entries)."""
    ctx = _TARGETS[i].ctx
    ctx._sims = {}  # return every solve of this task, also those an earlier task left in this worker
    fn(_TARGETS, i, *args)
    return ctx._sims


def _value(fn: Callable, *args):
    """In a worker: ``fn(targets, *args)``."""
    return fn(_TARGETS, *args)


class Prefetch:
    """Tasks ahead of the serial pass (``wait(tag)`` puts a task's solves into the trials' memos),
    and a step's independent fits at once (``map``)."""

    def __init__(self, targets: list, workers: int):
        global _TARGETS
        self.targets = targets
        self.pending: dict[str, list[tuple[int, Future]]] = {}
        self.pool = None
        if workers > 1 and sys.platform.startswith("linux"):  # fork is safe with numpy's BLAS there
            _TARGETS = targets
            self.pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"))

    def solves(self, tag: str, fn: Callable, *args) -> None:
        """Run ``fn(targets, i, *args)`` ahead for every trial ``i`` (its solves under ``tag``)."""
        if self.pool is not None:
            self.pending[tag] = [(i, self.pool.submit(_solves, fn, i, *args)) for i in range(len(self.targets))]

    def value(self, fn: Callable, *args) -> Future | None:
        """``fn(targets, *args)`` ahead; None when nothing runs ahead (the caller computes it)."""
        return None if self.pool is None else self.pool.submit(_value, fn, *args)

    def map(self, fn: Callable, calls: list[tuple], cost: Callable | None = None) -> list:
        """``[fn(targets, *args) for args in calls]``, the calls at the same time on the pool (in
        this process, one after the other, when there is none), the results in the order of
        ``calls``. ``cost(*args)``: a rough duration; the longest are started first, so that a
        long task does not trail the step. A task's arguments travel pickled: use what it
        returns, not an argument it changed (that change stays in the worker)."""
        if self.pool is None:
            return [fn(self.targets, *args) for args in calls]
        order = sorted(range(len(calls)), key=lambda k: -cost(*calls[k])) if cost else range(len(calls))
        futures = {k: self.pool.submit(_value, fn, *calls[k]) for k in order}
        return [futures[k].result() for k in range(len(calls))]

    def wait(self, tag: str) -> None:
        for i, fut in self.pending.pop(tag, []):
            memo = self.targets[i].ctx._sims
            for key, sim in fut.result().items():
                memo.setdefault(key, sim)

    def __enter__(self) -> Prefetch:
        return self

    def __exit__(self, *exc) -> None:
        global _TARGETS
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        _TARGETS = None
