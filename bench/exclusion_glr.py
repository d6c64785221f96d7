"""Per-step cost of the exclusion bank with and without the sequential (GLR) test (issue 10).

``python -m bench.exclusion_glr``: paper model, m = 10, q = 5 (638 candidates), one data stream,
120 steps in one mode, the first 20 not timed; BLAS pinned to one thread. Rows: windowed chi-square
alone, + the window-limited GLR (the default), + the matched-subspace GLR (``matched=True``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from mtd.exclusion import ExclusionBank, ExclusionConfig  # noqa: E402
from mtd.model import paper_model  # noqa: E402
from mtd.plant import Plant  # noqa: E402


def main() -> None:
    model = paper_model(0)
    for window, matched in ((0, False), (30, False), (30, True)):
        bank = ExclusionBank(model, ExclusionConfig(glr_window=window, matched=matched))
        plant = Plant(model, np.random.default_rng(0))
        t_cov = t_mean = 0.0
        for k in range(120):
            y = plant.read(0)[None]
            t0 = time.perf_counter()
            bank.advance_covariance(0, 0 if k else None)
            t1 = time.perf_counter()
            bank.identify(bank.update_means(y))
            t2 = time.perf_counter()
            plant.advance(0, None)
            if k >= 20:
                t_cov, t_mean = t_cov + t1 - t0, t_mean + t2 - t1
        print(f"glr_window={window:2d} matched={matched!s:5}: covariances {t_cov / 100 * 1e3:.2f} ms, "
              f"means + tests + rule {t_mean / 100 * 1e3:.2f} ms per step")


if __name__ == "__main__":
    main()
