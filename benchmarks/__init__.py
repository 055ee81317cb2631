"""Speed and size measurements of meshwave and baseline codecs (not part of the library).

Importing this package pins BLAS to one thread unless the caller set it: on a shared 2-core
machine, multi-threaded OpenBLAS spin-waits and distorts every timing.
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
