"""The test process starts like every process of the project: one BLAS thread."""

from firmware_py.kernel.process import limit_blas_threads

limit_blas_threads()
