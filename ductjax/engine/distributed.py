"""Several processes (on one host or many) computing one study, through JAX's own runtime.

``jax.distributed.initialize`` connects the processes to one coordination service (run by
process 0). A study then splits every chunk's sample range by process index: each process
computes its share on its local devices (:func:`ductjax.engine.montecarlo.evaluate`), the shares are
gathered with a collective (``multihost_utils.process_allgather``; on CPU through gloo), and
process 0 alone commits the chunk and writes the results file. Nothing else is shared, so no
shared filesystem is needed. Small control messages (the list of chunks still to do, or the
error that stops the study) go through the coordination service's key-value store.

A process that dies stops sending heartbeats; after ``heartbeat_timeout`` seconds the
coordination service reports it and terminates the others ("Terminating process because the
JAX distributed service detected fatal errors ... another task died"). Every chunk committed
before that is kept, and rerunning the same command resumes from it.
"""

from __future__ import annotations

import itertools
import json
import os
from typing import Any

import jax
import numpy as np

from ductjax.base.jaxsetup import device_count  # re-exported: the devices of a study
from ductjax.model.config import StudyError

__all__ = [
    "initialize",
    "cluster_detected",
    "device_count",
    "share",
    "broadcast_from_0",
    "gather_to_0",
]

#: Seconds a process waits for process 0's message (the chunks to do) before it gives up.
#: Process 0 sends it right after reading the partial directory, before any computation.
MESSAGE_TIMEOUT_S = 600


def cluster_detected() -> bool:
    """Whether this process is one task of several launched by a cluster manager.

    Slurm: ``srun`` sets ``SLURM_STEP_NODELIST`` and ``SLURM_NTASKS`` (a batch script outside
    ``srun`` is one process, even with ``--ntasks`` > 1). Open MPI: ``OMPI_COMM_WORLD_SIZE``.
    JAX's own detection (``jax._src.clusters``) then finds the coordinator and process index.
    """
    env = os.environ
    if "SLURM_STEP_NODELIST" in env and int(env.get("SLURM_NTASKS", "1")) > 1:
        return True
    return int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    heartbeat_timeout_s: int = 100,
) -> bool:
    """Join a multi-process study; call it before any JAX computation.

    With all three of ``coordinator`` (HOST:PORT of process 0), ``num_processes`` and
    ``process_id``, those are used. With none of them, and a cluster environment
    (:func:`cluster_detected`), ``jax.distributed.initialize()`` detects them itself. With
    none and no cluster, nothing happens: one process, as without this call.

    Returns:
        Whether this process is now one of several.

    Raises:
        StudyError: only some of the three were given, or they are inconsistent.
    """
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise StudyError("--coordinator, --num-processes and --process-id go together")
    if not any(given) and not cluster_detected():
        return False
    if all(given) and not 0 <= process_id < num_processes:
        raise StudyError(f"--process-id {process_id} is not in [0, {num_processes})")
    # The CPU backend has no cross-process collectives unless told which library to use; it
    # must be set before the backend starts. GPUs use NCCL and ignore this.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator, num_processes, process_id, heartbeat_timeout_seconds=heartbeat_timeout_s
        )
    except ValueError as exc:  # a launcher JAX does not detect (e.g. Open MPI 5's mpirun)
        raise StudyError(
            f"a multi-process launch was detected, but jax.distributed could not set itself "
            f"up ({exc}); give --coordinator, --num-processes and --process-id"
        ) from exc
    return jax.process_count() > 1


def share(start: int, stop: int, chunk: int) -> tuple[np.ndarray, int, int]:
    """This process's share of samples [start, stop), a chunk of at most ``chunk``.

    Every process gets ``ceil((stop - start) / P)`` indices, the same count on all (a
    collective needs equal shapes); past ``stop`` they repeat ``stop - 1``, padding that the
    gather drops.

    Returns:
        (indices [size] uint32, how many of them are real, the padded size of a full chunk's
        share, for ``pad_to``).
    """
    p, n_proc = jax.process_index(), jax.process_count()
    size = -(-(stop - start) // n_proc)
    first = start + p * size
    idx = np.minimum(np.arange(first, first + size), stop - 1).astype(np.uint32)
    return idx, int(np.clip(stop - first, 0, size)), -(-chunk // n_proc)


def gather_to_0(tree: Any, n_real: int) -> Any:
    """Concatenate every process's share (leaves with a leading [size] axis), in process
    order, without the padding rows; process 0 gets the result, the others ``None``.

    A collective: every process must call it with the same shapes."""
    from jax.experimental import multihost_utils

    counts = multihost_utils.process_allgather(np.array([n_real], np.int64)).reshape(-1)
    stacked = multihost_utils.process_allgather(tree)  # leaves [P, size, ...]
    if jax.process_index() != 0:
        return None
    return jax.tree_util.tree_map(
        lambda x: np.concatenate([np.asarray(x[q, :c]) for q, c in enumerate(counts)]),
        stacked,
    )


_message_ids = itertools.count()


def broadcast_from_0(value: Any = None) -> Any:
    """Process 0's JSON-able ``value``, on every process, through the key-value store.

    Process 0 may send ``{"error": message}``; the others then raise :class:`StudyError`
    with it, so a refusal (an existing file, a partial study from another configuration)
    stops every process with process 0's message.
    """
    client = jax._src.distributed.global_state.client  # the runtime jax.distributed started
    key = f"ductjax/message/{next(_message_ids)}"
    if jax.process_index() == 0:
        client.key_value_set(key, json.dumps(value))
        return value
    try:
        got = json.loads(client.blocking_key_value_get(key, MESSAGE_TIMEOUT_S * 1000))
    except Exception as exc:  # the runtime's error: a timeout, or process 0 is gone
        raise StudyError(f"no word from process 0 in {MESSAGE_TIMEOUT_S} s: {exc}") from exc
    if isinstance(got, dict) and "error" in got:
        raise StudyError(f"process 0: {got['error']}")
    return got
