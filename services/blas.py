"""One BLAS thread per calling thread in the service's processes, unless the environment says.

A job's matrices are small (a few hundred frames by a few thousand coordinates): OpenBLAS's
own threads cost more than they save there (three times the CPU of the triangulation on 2
cores) and spin against the worker's other threads and processes (bench/bench_job.py).
OpenBLAS reads these when NumPy loads it, so ``services.cli.service`` (serve, worker)
imports this module before anything imports NumPy.
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
