"""``cranio batch --ray``: the same workers as the local mode, as a Ray Data actor pool.

The driver (cranio.batch) expands the inputs, names the outputs and drops the inputs already done;
Ray Data gets that to-do list as a dataset and runs ``map_batches`` over a pool of actors, each holding
one :class:`cranio.batch.Worker` (one bundle load, ``num_threads`` ONNX Runtime threads, reserved as
``num_cpus`` so that actors x threads = the cluster's CPUs). Each actor writes its outputs itself (an
output folder on a file system every node mounts, for a cluster) and returns the table rows, which the
driver journals as they stream back. An actor that dies is restarted by Ray and its batch retried;
outputs are written by rename, so a retried input just writes the same files again.

Imported only for ``--ray``: ``import cranio`` and the local modes never import ray.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
from typing import Any, Callable, Dict, List, Optional

from .batch import BatchUsage, Job, Task, Worker, cores
from .errors import CranioError

#: how long a cluster address may take to accept a connection
CONNECT_TIMEOUT_S = 10.0
#: inputs per map_batches call: small, so a retried batch redoes little and progress moves smoothly
BATCH_SIZE = 2


class PredictorActor:
    """A Ray Data callable class: one Worker per actor, built once."""

    def __init__(self, job: Dict[str, Any]):
        self.worker = Worker(Job(**job))

    def __call__(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        import numpy as np
        rows = [json.dumps(self.worker.run(os.fsdecode(bytes(p)), str(n), str(k)), ensure_ascii=False)
                for p, n, k in zip(batch["path"], batch["name"], batch["key"])]
        return {"row": np.array(rows, dtype=object)}


def _reachable(address: str) -> None:
    """ray.init retries an address that does not answer for minutes: say so in seconds instead."""
    import socket
    m = re.fullmatch(r"(?:ray://)?\[?([^\]/]+?)\]?:(\d+)", address)
    if m is None:  # "auto" and other forms: ray.init itself fails fast
        return
    try:
        socket.create_connection((m.group(1), int(m.group(2))), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise BatchUsage(f"--ray {address}: cannot connect ({e.strerror or e})") from None


_started = False  # this module called ray.init (and so shuts Ray down after the run)


def connect(address: str) -> None:
    """Connects to the cluster at ``address`` (or starts a local Ray), before the progress bar shows."""
    global _started
    import ray
    if ray.is_initialized():  # a caller's own ray.init (the API, a notebook): use it as it is
        return
    kwargs: Dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False, "include_dashboard": False}
    try:
        if address == "local":
            ray.init(num_cpus=cores(), **kwargs)
        else:
            # a cluster: the workers need cranio installed (pip install "cranio[ray]" on every node)
            kwargs.pop("include_dashboard")
            _reachable(address)
            ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise BatchUsage(f"--ray {address}: cannot start or reach Ray ({str(e).splitlines()[0] if str(e) else e})") from None
    _started = True


def run_ray(address: str, job: Job, tasks: List[Task], workers: Optional[int], threads: int,
            on_row: Callable[[Dict[str, Any]], None]) -> None:
    """Runs ``tasks`` (see cranio.batch.Task) on a Ray Data actor pool; ``on_row`` gets each row as it arrives."""
    import ray
    import ray.data

    global _started
    connect(address)
    try:
        for name in ("ray", "ray.data", "ray.data._internal.progress"):  # its notices would break our bar
            logging.getLogger(name).setLevel(logging.ERROR)
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False  # ours (tqdm) counts finished inputs, with the skipped ones
        ctx.enable_auto_log_stats = False
        cpus = int(ray.cluster_resources().get("CPU", 1))
        if threads > cpus:
            raise BatchUsage(f"--threads {threads}: the Ray cluster has only {cpus} CPUs")
        n = workers or max(1, cpus // threads)
        n = min(n, math.ceil(len(tasks) / BATCH_SIZE))
        # paths as bytes: a file name that is not UTF-8 cannot be an Arrow string
        ds = ray.data.from_items([{"path": os.fsencode(real), "name": nm, "key": k} for _, k, nm, real in tasks],
                                 override_num_blocks=max(1, min(len(tasks), 4 * n)))
        ds = ds.map_batches(PredictorActor, fn_constructor_kwargs={"job": dataclasses.asdict(job)},
                            batch_size=BATCH_SIZE, batch_format="numpy", num_cpus=threads,
                            # Ray Data's defaults restart a dead actor and retry its batch (max_restarts=-1)
                            compute=ray.data.ActorPoolStrategy(size=n, max_tasks_in_flight_per_actor=2))
        try:
            for batch in ds.iter_batches(batch_size=None, batch_format="numpy", prefetch_batches=0):
                for r in batch["row"]:
                    on_row(json.loads(r))
        except KeyboardInterrupt:
            raise
        except CranioError:
            raise
        except Exception as e:  # a Ray failure (an actor that cannot start, a lost node): one line, not a trace
            msg = str(e).strip().splitlines()
            raise CranioError(f"the Ray run failed ({type(e).__name__}: {msg[-1] if msg else ''}); "
                              f"a rerun resumes where it stopped") from None
    finally:
        if _started:
            ray.shutdown()
            _started = False
