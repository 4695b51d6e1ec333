"""Many files, one model: fits spread over the local devices and, with jax.distributed, over
processes on several hosts.

Each file is fitted whole by `fitbrdf.fit.fit` on one device, so its result does not depend
on how many devices or processes share the batch: it is the one-device result, bit for bit
(tests/test_batch.py, on CPU with XLA_FLAGS=--xla_force_host_platform_device_count=2 and with
two processes).  Files are not stacked into one vmapped solve sharded across devices: a fit's
stages and step counts differ from file to file, and vmapped, every file would run the
slowest one's steps through both sides of every branch of the solver (the scout's note in
solve.py measured that cost on three starts).

Within a process, worker threads (`workers_for(device)` per device: two on a CPU, one on an
accelerator; `devices`, default jax.local_devices()) take the next file from a shared queue
and fit it on their device (`fit`'s `device`: the fit commits the arrays it puts to a
jax.sharding.SingleDeviceSharding of it and makes it the thread's default device, so that its
programs run there), while a reader thread of each reads the file after it.  JAX releases
the GIL while a device computes, so the devices and workers work at once and reading
overlaps fitting.  On a CPU, JAX has one device unless XLA_FLAGS asks for more
(`cpu_devices_flag`), and one is what to use: a fit already spreads its large operations over
the cores, two workers fill the cores its serial parts leave idle, and a second CPU device
compiles every program again (on 20 MERL files two CPU devices ran 0.78x as fast as one,
benchmarks/batch_merl.py, docs/benchmarks.md).  More devices pay where they are separate
accelerators, and processes where they are separate hosts.

Across processes, after `jax.distributed.initialize`: process k of P takes files k, k + P,
...; the outcomes are gathered to every process (`multihost_utils.process_allgather` of their
JSON text), in input order, so that process 0 can write the table.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import jax
import numpy as np

from ..errors import FitbrdfError
from ..io import read_samples
from ..io.samples import Samples


@dataclasses.dataclass
class Outcome:
    """One file of a batch: the fit's result dict (FitResult.to_dict()) or the error message."""

    path: str
    result: dict | None
    error: str | None
    device: str
    process: int
    time_s: float

    @property
    def converged(self) -> bool:
        return self.result is not None and self.result["status"] == "successful"


def cpu_devices_flag(count: int) -> str:
    """The XLA flag that gives JAX `count` CPU devices; it must be in XLA_FLAGS before JAX
    starts its CPU backend."""
    return f"--xla_force_host_platform_device_count={int(count)}"


def _fit_one(path: str, model, reading: Future, device, fit_options) -> Outcome:
    """Fit the file whose reading (a Future of its Samples) was started ahead; time_s counts
    from when this file's turn came, so it includes any wait for the reading to end."""
    from .solve import fit

    start = time.perf_counter()
    result = error = None
    try:
        result = fit(reading.result(), model, device=device, **fit_options).to_dict()
    except FitbrdfError as exc:
        error = str(exc)
    except OSError as exc:
        error = f"{exc.filename or path}: {exc.strerror or exc}"
    return Outcome(path, result, error, str(device), jax.process_index(), time.perf_counter() - start)


def workers_for(device) -> int:
    """Fits at once on a device by default: two on a CPU, one on an accelerator.  A CPU fit
    leaves cores idle in its serial parts (Python, numpy gathers, solves on a few thousand
    samples), which a second fit fills; the two share the device's compiled programs, where a
    second CPU device compiles its own (30 MERL files: 28.8 s against 32.4 s with one)."""
    return 2 if device.platform == "cpu" else 1


def fit_files(paths: Sequence[str], model="ggx+lambert", *, devices=None, workers_per_device: int | None = None,
              read: Callable[[str], Samples] = read_samples,
              on_done: Callable[[Outcome], None] | None = None, **fit_options) -> list[Outcome]:
    """Fit `model` to every file of `paths`; one Outcome per file, in the order of `paths`,
    on every process.  devices: this process's devices to use (default all local ones);
    workers_per_device: fits at once on each (default `workers_for(device)`); read: path ->
    Samples; on_done(outcome) is called from the worker threads as each of this process's files
    ends; fit_options go to fitbrdf.fit.fit."""
    paths = [str(p) for p in paths]
    devices = list(devices) if devices is not None else jax.local_devices()
    if not devices:
        raise FitbrdfError("no device to fit on")
    rank, n_processes = jax.process_index(), jax.process_count()
    mine = list(range(rank, len(paths), n_processes))
    work: queue.Queue[int] = queue.Queue()
    for index in mine:
        work.put(index)
    outcomes: dict[int, Outcome] = {}
    failures: list[BaseException] = []

    def worker(device):
        # Each worker reads its next file while it fits the current one: reading and checking
        # a MERL file takes about a fifth of a warm fit's time, and numpy's file reads and
        # copies release the GIL.
        with ThreadPoolExecutor(max_workers=1) as reader:
            def read_next():
                try:
                    index = work.get_nowait()
                except queue.Empty:
                    return None
                return index, reader.submit(read, paths[index])

            pending = read_next()
            while pending is not None and not failures:
                index, reading = pending
                pending = read_next()
                try:
                    outcome = _fit_one(paths[index], model, reading, device, fit_options)
                except BaseException as exc:  # a bug, not bad input: re-raised in the caller
                    failures.append(exc)
                    return
                outcomes[index] = outcome
                if on_done is not None:
                    on_done(outcome)

    # Round robin, so that every device has a worker when there are fewer files than slots.
    counts = [workers_per_device or workers_for(device) for device in devices]
    slots = [device for k in range(max(counts)) for device, count in zip(devices, counts) if k < count]
    threads = [threading.Thread(target=worker, args=(device,), daemon=True) for device in slots[:max(len(mine), 1)]]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if failures:
        raise failures[0]
    if n_processes > 1:
        outcomes = _gather(outcomes)
    return [outcomes[index] for index in range(len(paths))]


@contextlib.contextmanager
def _stdout_to_stderr():
    """Output written to file descriptor 1 goes to 2 meanwhile: gloo, JAX's CPU collectives,
    prints its connection messages on stdout, where they would corrupt `fitbrdf fit --json`."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _gather(local: dict[int, Outcome]) -> dict[int, Outcome]:
    """Every process's outcomes, on every process."""
    from jax.experimental import multihost_utils

    # allow_nan: a result holds NaN where a quantity is undefined, and JSON carries it as NaN.
    text = json.dumps([[index, dataclasses.asdict(outcome)] for index, outcome in local.items()]).encode()
    with _stdout_to_stderr():
        sizes = np.asarray(multihost_utils.process_allgather(np.array([len(text)], np.int64))).ravel()
        padded = np.zeros(int(sizes.max()), np.uint8)
        padded[:len(text)] = np.frombuffer(text, np.uint8)
        gathered = np.asarray(multihost_utils.process_allgather(padded))
    merged = {}
    for size, row in zip(sizes, gathered.reshape(len(sizes), -1)):
        for index, fields in json.loads(row[:int(size)].tobytes().decode()):
            merged[int(index)] = Outcome(**fields)
    return merged
