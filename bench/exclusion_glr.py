"""Per-step cost of the exclusion bank with and without the sequential (GLR) test (issue 10).

``python -m bench.exclusion_glr``: paper model, m = 10, q = 5 (638 candidates), one data stream,
60 steps in one mode, the first 10 not timed, the configurations taking turns every step; BLAS
pinned to one thread. Rows: windowed chi-square alone, + the window-limited GLR (the default),
+ the matched-subspace GLR (``matched=True``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time

import numpy as np

from mtd.exclusion import ExclusionBank, ExclusionConfig
from mtd.model import paper_model
from mtd.plant import Plant


def main() -> None:
    model = paper_model(0)
    configs = {"windowed chi-square alone": ExclusionConfig(glr_window=0),
               "+ GLR (default)": ExclusionConfig(),
               "+ GLR + matched": ExclusionConfig(matched=True)}
    banks = {name: ExclusionBank(model, cfg) for name, cfg in configs.items()}
    plant = Plant(model, np.random.default_rng(0))
    cost = {name: [0.0, 0.0] for name in banks}
    # The banks take turns on every step, so a changing machine load affects them alike.
    for k in range(60):
        y = plant.read(0)[None]
        for name, bank in banks.items():
            t0 = time.perf_counter()
            bank.advance_covariance(0, 0 if k else None)
            t1 = time.perf_counter()
            bank.identify(bank.update_means(y))
            t2 = time.perf_counter()
            if k >= 10:
                cost[name][0] += t1 - t0
                cost[name][1] += t2 - t1
        plant.advance(0, None)
    for name, (c, mn) in cost.items():
        print(f"{name:26s}: covariances {c / 50 * 1e3:8.2f} ms, means + tests + rule {mn / 50 * 1e3:7.2f} ms per step")


if __name__ == "__main__":
    main()
