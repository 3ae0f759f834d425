"""prepare's worker processes: work units run in forked workers, one task at a time, so that a failure names its unit.

`run_units(fn, tasks, workers, desc, labels, error=...)` runs `fn` over `tasks` and returns the results in task
order. A task that raises, or a worker that dies (a reader crashing in native code), ends the run within seconds
with `error` (prepare's PrepareError) naming `labels[i]`, never a hang; the worker's traceback travels as its
`__cause__` (`WorkerTraceback`).
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import signal
import traceback
from typing import Any

from tqdm import tqdm


class WorkerTraceback(Exception):
    """The traceback of an exception raised in a worker process (the `__cause__` of a PrepareError)."""

    def __str__(self) -> str:
        return "\n" + str(self.args[0])


def _how_it_ended(code: int | None) -> str:
    if code is None:
        return "ended without an exit code"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name} (exit code {code})"
    return f"exited with code {code}"


def _worker_loop(fn, conn) -> None:
    """A worker process: run `fn` on each (index, task) received, send (index, ok, result or message, traceback)."""
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        i, task = msg
        try:
            res = fn(task)
        except Exception as e:  # sent back as text: any exception, picklable or not
            conn.send((i, False, f"{type(e).__name__}: {e}", traceback.format_exc()))
        else:
            conn.send((i, True, res, None))


def run_units(
    fn,
    tasks: list,
    workers: int,
    desc: str,
    labels: list[str],
    *,
    in_process: bool = True,
    error: type[Exception] = RuntimeError,
) -> list:
    """`fn` over `tasks`, results in task order, with a progress bar.

    `labels[i]` says what task i works on (e.g. "map file X"); it is named in the `error` raised
    when the task raises or its worker dies. With `workers` <= 1 and `in_process`, tasks run in this
    process; otherwise in forked worker processes that get one task at a time, so the task a dead
    worker held is known (a dead worker ends the run within seconds, never a hang).
    """
    if not tasks:
        return []
    if workers <= 1 and in_process:
        out = []
        for t, label in zip(tqdm(tasks, desc=desc, unit="unit"), labels, strict=True):
            try:
                out.append(fn(t))
            except Exception as e:
                raise error(f"prepare: {label} failed: {type(e).__name__}: {e}") from e
        return out
    return _run_in_workers(fn, tasks, workers, desc, labels, error)


def _start_workers(fn, n: int, procs: list, conns: list) -> None:
    """Start `n` forked workers running `_worker_loop(fn)`, appending each to `procs` and its pipe end to `conns`
    as it starts (so that a failure halfway still stops those that run)."""
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    for _ in range(n):
        parent, child = ctx.Pipe()
        p = ctx.Process(target=_worker_loop, args=(fn, child), daemon=True)
        p.start()
        child.close()
        procs.append(p)
        conns.append(parent)


def _stop_workers(procs: list, conns: list) -> None:
    """End every worker still alive (terminate, then kill) and close the pipes."""
    for p in procs:
        if p.is_alive():
            p.terminate()
            p.join(5)
            if p.is_alive():
                p.kill()
                p.join()
    for c in conns:
        c.close()


def _run_in_workers(fn, tasks: list, workers: int, desc: str, labels: list[str], error: type[Exception]) -> list:
    """`run_units` in forked worker processes, one task per worker at a time."""
    procs: list = []
    conns: list = []
    results: list[Any] = [None] * len(tasks)
    busy: dict[int, int] = {}  # worker -> index of the task it holds
    nxt = 0
    bar = tqdm(total=len(tasks), desc=desc, unit="unit")
    try:
        _start_workers(fn, max(1, min(workers, len(tasks))), procs, conns)

        def died(w: int, label: str) -> Exception:
            procs[w].join(5)
            return error(
                f"prepare: the worker process {label} {_how_it_ended(procs[w].exitcode)}; a reader crashing "
                "in native code (e.g. lanelet2 on a map whose references are broken) ends like this: fix or "
                "remove that file and rerun (finished units are kept)"
            )

        def feed(w: int) -> None:
            nonlocal nxt
            if nxt < len(tasks):
                try:
                    conns[w].send((nxt, tasks[nxt]))
                except OSError:  # the worker ended between two tasks
                    raise died(w, "(between two units)") from None
                busy[w] = nxt
                nxt += 1

        for w in range(len(procs)):
            feed(w)
        while busy:
            ready = set(mp.connection.wait([conns[w] for w in busy] + [procs[w].sentinel for w in busy]))
            for w in list(busy):
                i = busy[w]
                if conns[w] in ready or conns[w].poll():
                    try:
                        _, ok, value, tb = conns[w].recv()
                    except EOFError:
                        raise died(w, labels[i]) from None
                    if not ok:
                        raise error(f"prepare: {labels[i]} failed: {value}") from WorkerTraceback(tb)
                    results[i] = value
                    del busy[w]
                    bar.update(1)
                    feed(w)
                elif procs[w].sentinel in ready:
                    raise died(w, labels[i])
        for c in conns:
            c.send(None)
        for p in procs:
            p.join(5)
    finally:
        bar.close()
        _stop_workers(procs, conns)
    return results
