"""Map a function over named items on a Dask cluster, one output file per item: resumable, atomic, with progress.

The engine of `planner batch`, and of any job that turns many inputs into one file each (training data, for
one). An item whose output exists is skipped unless forced; each output is written to a temporary file in the
output folder and renamed into place, so an interrupted run leaves whole files only; a task that raises is
reported (its name and a one-line reason, also in `<name>.error.json`) and never stops the others.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import secrets
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ERROR_SUFFIX = ".error.json"  # <name>.error.json: why an item failed; removed when it later succeeds
TASKS_PER_THREAD = 4  # tasks in flight per worker thread: workers never wait, and results never pile up


@dataclass(frozen=True)
class Item:
    """One unit of work: `fn(*args)` on a worker, written to `<name><suffix>` in the output folder."""

    name: str
    args: tuple = ()


@dataclass
class Summary:
    """What a run did: names done, skipped (output already there) and failed (name -> one-line reason)."""

    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0

    def line(self) -> str:
        return (f"{len(self.done)} done, {len(self.skipped)} skipped (output exists), {len(self.failed)} failed, "
                f"{self.wall_s:.1f} s")


def write_json(path: Path, data: Any) -> None:
    """A JSON document on one line, as `planner solve -o` writes it."""
    path.write_text(json.dumps(data, indent=None) + "\n")


def write_atomically(path: Path, write: Callable[[Path, Any], None], data: Any) -> None:
    """`write(tmp, data)` to a temporary file beside `path` (hidden, unique), then rename it into place (atomic
    on POSIX): readers and a resumed run see the whole file or none."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    try:
        write(tmp, data)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def reason_of(exc: BaseException) -> str:
    """One line on why a task failed: the exception's first line, else its type."""
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


@dataclass(frozen=True)
class _Failed:
    """What a task that raised returns: its one-line reason (an exception may not survive pickling)."""

    reason: str


def _guarded(fn: Callable, *args: Any) -> Any:
    """fn(*args) on a worker, its failure returned rather than raised (the worker logs no traceback)."""
    try:
        return fn(*args)
    except Exception as exc:
        return _Failed(reason_of(exc))


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="task", file=sys.stderr, disable=not enabled, dynamic_ncols=True)


def _windowed(client, fn: Callable, pending: list[Item], window: int) -> Iterator[tuple[Item, Any]]:
    """(item, finished future) as tasks end, with at most `window` submitted and not yet collected."""
    from distributed import as_completed

    queue = iter(pending)
    by_key: dict[str, Item] = {}

    def submit(item: Item):
        future = client.submit(_guarded, fn, *item.args, pure=False)
        by_key[future.key] = item
        return future

    running = as_completed([submit(item) for item in itertools.islice(queue, window)])
    for future in running:
        yield by_key.pop(future.key), future
        future.release()
        nxt = next(queue, None)
        if nxt is not None:
            running.add(submit(nxt))


def map_to_files(
    client,
    fn: Callable,
    items: Iterable[Item],
    out_dir: str | Path,
    *,
    suffix: str = ".json",
    write: Callable[[Path, Any], None] = write_json,
    force: bool = False,
    failed: Mapping[str, str] | None = None,
    progress: bool = True,
    desc: str = "tasks",
) -> Summary:
    """Run `fn(*item.args)` on the cluster behind `client` for every item whose output `out_dir/<name><suffix>`
    is absent (every item with `force`), and `write(path, result)` each result atomically as it arrives.

    fn must be picklable (a module-level function) and importable on the workers. failed: items already known
    bad (name -> reason, e.g. an unreadable input), reported as failures without running. Each failure is
    printed to stderr and written to `<name>.error.json`; a later success removes that file."""
    started = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = Summary()
    for name, reason in (failed or {}).items():
        _record_failure(summary, out, name, reason)
    pending = []
    for item in items:
        if not force and (out / f"{item.name}{suffix}").exists():
            summary.skipped.append(item.name)
        else:
            pending.append(item)
    window = max(1, TASKS_PER_THREAD * sum(client.nthreads().values()))
    with _progress(len(pending), desc, progress) as bar:
        for item, future in _windowed(client, fn, pending, window):
            try:
                result = future.result()
            except Exception as exc:  # the cluster's, e.g. a worker that died in the task: reported, the batch goes on
                result = _Failed(reason_of(exc))
            if isinstance(result, _Failed):
                _record_failure(summary, out, item.name, result.reason)
            else:
                write_atomically(out / f"{item.name}{suffix}", write, result)
                with contextlib.suppress(FileNotFoundError):
                    (out / f"{item.name}{ERROR_SUFFIX}").unlink()
                summary.done.append(item.name)
            bar.update()
    summary.wall_s = time.perf_counter() - started
    return summary


def _record_failure(summary: Summary, out: Path, name: str, reason: str) -> None:
    from tqdm import tqdm

    summary.failed[name] = reason
    write_atomically(out / f"{name}{ERROR_SUFFIX}", write_json, {"name": name, "error": reason})
    tqdm.write(f"failed: {name}: {reason}", file=sys.stderr)  # above the progress bar, which stays whole
