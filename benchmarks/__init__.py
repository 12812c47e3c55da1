"""Benchmarks for issue 7 (run as ``python -m benchmarks.<name>``; see README.md)."""

import os

# The machines are small and shared: a multi-threaded BLAS on these tiny matrices only
# fights the other jobs for the cores (measured: a 60 x 60 solve went from 27 us to
# 67 ms under load). Every method below is timed single-threaded, baseline included.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
