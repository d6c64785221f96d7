"""The service processes (``python -m services.<role>``): a config, a node (``mtd.nodes``) and the runtime.

Importing this package pins BLAS/OpenMP to one thread per process (``services.common.pin_blas``):
``python -m services.<role>`` imports it before anything else, so before numpy is loaded, which is
the only moment the BLAS library reads these variables. An explicit value in the environment wins.
"""

import os as _os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_variable, "1")
