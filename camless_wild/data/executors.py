"""Where per-item tasks run: in this process, in a supervised pool of spawned processes, or on a Dask cluster.

A task is a picklable callable `task(item, on_frames) -> result` (e.g. `functools.partial` of a module-level function);
`on_frames(n)` reports progress and is None where no progress channel exists (Dask). A task should not raise for bad
input; when its process dies or the cluster loses it, `on_failed(item, message)` is called instead of `on_done`. A task
that raises OutputError (the disk refused a write: a condition of the machine, not of the item) stops the whole run:
no item starts after it, the pool's items in flight finish (Dask's are cancelled), then the error reaches the caller.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from collections.abc import Callable
from typing import Any

from camless_wild import options
from camless_wild.errors import CamlessError, ConfigError, OutputError
from camless_wild.fresh_process import die_with_parent

Task = Callable[[Any, Callable[[int], None] | None], Any]


def _worker(wid: int, task: Task, tasks, results) -> None:
    """Body of a pool process (module level: importable under the spawn start method)."""
    die_with_parent()
    while True:
        item = tasks.get()
        if item is None:
            return
        try:
            result = task(item, lambda n: results.put(("frames", wid, n)))
        except Exception as e:  # the task's own error, reported as the item's failure; the worker lives on
            if isinstance(e, OutputError):
                results.put(("stop", wid, str(e)))
                return
            results.put(("failed", wid, str(e) if isinstance(e, CamlessError) else f"{type(e).__name__}: {e}"))
            continue
        results.put(("done", wid, result))


def run_serial(task: Task, items: list, on_done: Callable[[Any, Any], None], on_frames: Callable[[int], None]) -> None:
    for item in items:
        on_done(item, task(item, on_frames))


def run_local(
    task: Task,
    items: list,
    workers: int,
    on_done: Callable[[Any, Any], None],
    on_failed: Callable[[Any, str], None],
    on_frames: Callable[[int], None],
) -> None:
    """Supervised pool of spawned worker processes, one item at a time each: a crashed worker costs only the item it held."""
    if workers <= 1:
        run_serial(task, items, on_done, on_frames)
        return

    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    pending = list(reversed(items))
    slots: dict[int, tuple] = {}  # worker id -> (process, its task queue, the item it holds or None)
    stop: list[str] = []  # an OutputError's message: no new items, the ones in flight finish, then it is raised

    def start(w: int) -> None:
        tq = ctx.Queue()
        p = ctx.Process(target=_worker, args=(w, task, tq, results), daemon=True)
        p.start()
        slots[w] = (p, tq, None)

    def assign(w: int) -> None:
        p, tq, _ = slots[w]
        item = pending.pop() if pending else None
        tq.put(item)
        slots[w] = (p, tq, item)

    def handle(msg) -> None:
        kind, w, payload = msg
        if kind == "stop":  # that worker has exited
            stop.append(payload)
            pending.clear()
            p, tq, _ = slots[w]
            slots[w] = (p, tq, None)
            return
        if kind == "frames":
            on_frames(payload)
        elif kind in ("done", "failed"):
            item = slots[w][2]
            assign(w)
            (on_done if kind == "done" else on_failed)(item, payload)

    for w in range(min(workers, len(items))):
        start(w)
        assign(w)
    try:
        while any(s is not None for _, _, s in slots.values()):
            try:
                handle(results.get(timeout=0.5))
            except queue.Empty:
                pass
            for w, (p, _tq, item) in list(slots.items()):
                if item is None or p.is_alive():
                    continue
                while True:  # messages it sent before dying come first
                    try:
                        handle(results.get_nowait())
                    except queue.Empty:
                        break
                if slots[w][2] is item:
                    on_failed(
                        item,
                        f"the worker crashed (exit code {p.exitcode}) on this source; the file is probably damaged",
                    )
                    start(w)
                    assign(w)
    finally:
        for p, _tq, _ in slots.values():
            if p.is_alive():
                p.terminate()
        for p, _, _ in slots.values():
            p.join(timeout=5)
    if stop:
        raise OutputError(stop[0])


def run_dask(
    task: Task,
    items: list,
    workers: int,
    scheduler: str | None,
    on_done: Callable[[Any, Any], None],
    on_failed: Callable[[Any, str], None],
    key: Callable[[Any], str] = str,
) -> None:
    """The same task on a Dask cluster (a local one on loopback when no scheduler is given)."""

    try:
        from distributed import Client, LocalCluster, as_completed  # lazy: spares importing distributed
    except ImportError:
        raise ConfigError("--executor dask needs the dask extra: pip install 'camless-wild[dask]'") from None
    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
    else:
        cluster = LocalCluster(
            n_workers=max(1, workers),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=40,
        )
        client = Client(cluster)
    try:
        futures = {client.submit(task, item, None, key=key(item), pure=False): item for item in items}
        for fut in as_completed(futures):
            item = futures[fut]
            try:
                result = fut.result()
            except OutputError:
                raise
            except Exception as e:  # the worker died
                on_failed(item, f"the Dask task failed ({type(e).__name__}: {str(e)[:150]})")
                continue
            on_done(item, result)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run(
    executor: str,
    task: Task,
    items: list,
    workers: int,
    on_done: Callable[[Any, Any], None],
    on_failed: Callable[[Any, str], None],
    on_frames: Callable[[int], None] | None = None,
    scheduler: str | None = None,
    key: Callable[[Any], str] = str,
) -> None:
    """Run task over items on the named executor (local | dask)."""
    frames = on_frames or (lambda n: None)
    if executor == "local":
        run_local(task, items, workers, on_done, on_failed, frames)
    elif executor == "dask":
        run_dask(task, items, workers, scheduler, on_done, on_failed, key)
    else:
        raise ConfigError(f"--executor must be one of {', '.join(options.EXECUTORS)}, not '{executor}'")
