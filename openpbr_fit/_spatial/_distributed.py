"""A spatially varying fit over several processes (hosts): ``jax.distributed`` and the host's collectives.

Every process fits its own share of the capture's image rows (:func:`row_share`) on its own devices; the texels
need nothing from one another but the shared unknowns.  What the processes do share goes through a
:class:`Collective`: the sums of the shared parameters' normal equations (S, b) and of the costs, the statistics
of the map tests, and in the end the maps themselves.  Each is an all-gather over every process
(``jax.experimental.multihost_utils.process_allgather``, over JAX's own collectives: gloo between CPU processes,
NCCL between GPUs) followed by the same reduction in every process, so that every process takes the same
decisions in the same order.  The search, on a small subset of texels, is gathered to every process and run by
each alike.

:func:`initialise` starts ``jax.distributed`` from the environment: ``JAX_COORDINATOR_ADDRESS`` (host:port of
process 0), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``, or where those are absent what JAX detects itself (Slurm,
Open MPI).  It must run before anything else touches JAX.
"""

from __future__ import annotations

import os
from typing import Tuple

import numpy as np

__all__ = ["Collective", "LOCAL", "initialise", "row_share"]


class Collective:
    """Reductions across the processes of a fit (one process: the identity)."""

    def __init__(self, count: int = 1, index: int = 0):
        self.count, self.index = int(count), int(index)

    @classmethod
    def of_jax(cls) -> "Collective":
        """The processes ``jax.distributed`` joined (one where it was not started)."""
        import jax

        return cls(jax.process_count(), jax.process_index())

    @property
    def lead(self) -> bool:
        """Whether this process is the one that writes the outputs."""
        return self.index == 0

    def gather(self, x) -> np.ndarray:
        """Every process's ``x`` (arrays of one dtype whose first axes may differ), concatenated in process
        order along the first axis."""
        x = np.asarray(x)
        if self.count == 1:
            return x
        rows = self._stack(np.asarray([x.shape[0] if x.ndim else 1]))[:, 0]
        flat = x.reshape((-1,) + x.shape[1:]) if x.ndim else x.reshape(1)
        top = int(rows.max())
        padded = np.zeros((top,) + flat.shape[1:], dtype=flat.dtype)
        padded[:len(flat)] = flat
        every = self._stack(padded)
        return np.concatenate([every[i, :int(n)] for i, n in enumerate(rows)], axis=0)

    def sum(self, x) -> np.ndarray:
        """Σ over the processes of ``x`` (every process the same array shape), in process order."""
        x = np.asarray(x)
        if self.count == 1:
            return x
        every = self._stack(x)
        out = every[0].copy()
        for part in every[1:]:
            out = out + part
        return out

    def first(self, x) -> np.ndarray:
        """Process 0's ``x`` (every process the same shape) in every process: where the processes' own
        arithmetic on the same sums could differ in the last bits (another host's BLAS), the one value they use."""
        x = np.asarray(x)
        return x if self.count == 1 else self._stack(x)[0]

    def first_text(self, text: str) -> str:
        """Process 0's ``text`` in every process."""
        if self.count == 1:
            return str(text)
        data = np.frombuffer(str(text).encode("utf-8"), dtype=np.uint8)
        length = int(self.gather(np.asarray([len(data)]))[0])
        return bytes(self.gather(data)[:length]).decode("utf-8")

    def total(self, x) -> float:
        return float(self.sum(np.asarray(float(x))))

    def all(self, x) -> np.ndarray:
        """Whether ``x`` (bool) holds in every process."""
        return self.sum(np.asarray(x, dtype=np.int64)) == self.count

    def barrier(self, name: str) -> None:
        if self.count > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(name)

    def _stack(self, x: np.ndarray) -> np.ndarray:
        """(count, *x.shape): every process's x, exactly (64-bit values travel as 64-bit ones)."""
        import jax
        from jax.experimental import multihost_utils

        kind = x.dtype
        send = x.astype(np.uint8) if kind == bool else x
        with jax.enable_x64(True):
            out = np.asarray(multihost_utils.process_allgather(send))
        return out.astype(kind)


LOCAL = Collective()


def initialise(timeout_s: int = 300) -> Collective:
    """Start ``jax.distributed`` from the environment (see the module) and return the processes' collective."""
    import jax

    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    count, index = os.environ.get("JAX_NUM_PROCESSES"), os.environ.get("JAX_PROCESS_ID")
    if jax.config.jax_platforms in (None, "", "cpu") and not os.environ.get("JAX_CPU_COLLECTIVES_IMPLEMENTATION"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # (CPU processes talk over gloo)
    if address and (count is None or index is None):
        raise ValueError("--distributed: JAX_COORDINATOR_ADDRESS is set but not JAX_NUM_PROCESSES and "
                         "JAX_PROCESS_ID; expected all three (or none, where Slurm or Open MPI set them)")
    if address:
        try:
            count, index = int(count), int(index)
        except ValueError:
            raise ValueError(f"--distributed: JAX_NUM_PROCESSES={count!r}, JAX_PROCESS_ID={index!r}; expected "
                             "integers, 0 <= JAX_PROCESS_ID < JAX_NUM_PROCESSES") from None
        if not 0 <= index < count:
            raise ValueError(f"--distributed: JAX_PROCESS_ID={index} with JAX_NUM_PROCESSES={count}; expected "
                             "0 <= JAX_PROCESS_ID < JAX_NUM_PROCESSES")
    try:
        if address:
            jax.distributed.initialize(address, count, index, initialization_timeout=timeout_s)
        else:
            jax.distributed.initialize(initialization_timeout=timeout_s)
    except (ValueError, RuntimeError) as e:
        raise ValueError(f"--distributed: jax.distributed did not start ({e}); expected JAX_COORDINATOR_ADDRESS "
                         "(host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID, or a Slurm or Open MPI "
                         "job") from e
    return Collective.of_jax()


def row_share(height: int, collective: Collective) -> Tuple[int, int]:
    """The image rows [y0, y1) this process fits: an equal, contiguous share of ``height``."""
    n, i = collective.count, collective.index
    return (height * i) // n, (height * (i + 1)) // n

