"""One BLAS thread per calling thread in the service's processes, unless the environment says.

A job's matrices are small (a few hundred frames by a few thousand coordinates): OpenBLAS's
own threads cost more than they save there (three times the CPU of the triangulation on 2
cores) and spin against the worker's other threads and processes (bench/bench_job.py).

OpenBLAS reads these once, when NumPy loads it, so the command line calls
:func:`one_thread_each` for the service's commands (serve, worker, …) before it imports their
module, and NumPy with it; importing this module sets nothing.
"""

from __future__ import annotations

import os

#: what OpenBLAS, OpenMP and MKL read their thread counts from
VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_thread_each() -> None:
    """Ask the BLAS libraries for one thread per calling thread, where the environment names no
    count of its own; to be called before NumPy is imported, as they read it only then."""
    for name in VARIABLES:
        os.environ.setdefault(name, "1")
