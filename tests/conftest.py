"""Shared fixtures: small named models (python-control style) and the paper model."""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np
import pytest

from mtd.model import Model, paper_model


@pytest.fixture(scope="session")
def paper():
    """The paper's example, generator seed 0: l=7, n=15, m=10."""
    return paper_model(0)


def random_structured_model(rng: np.random.Generator, n_modes: int = 2) -> Model:
    """sys432-style: 4 states in two 2-blocks (block 1 driven by block 2), 3 sensors, full R.

    Sensor 0 reads block 1 (sees everything), sensor 1 reads block 2 only (misses block 1), sensor 2
    reads block 1 and 2. Unobservable subspaces are structural and the same in every mode.
    """
    n, m = 4, 3
    A = np.zeros((n_modes, n, n))
    C = np.zeros((n_modes, m, n))
    for j in range(n_modes):
        A[j, :2, :2] = rng.uniform(-1, 1, (2, 2)) * 0.6 + np.eye(2) * 0.5
        A[j, :2, 2:] = rng.uniform(0.2, 1, (2, 2))
        A[j, 2:, 2:] = rng.uniform(-1, 1, (2, 2)) * 0.6 + np.eye(2) * 0.5
        C[j, 0, :2] = rng.uniform(0.5, 1, 2)
        C[j, 1, 2:] = rng.uniform(0.5, 1, 2)
        C[j, 2, :] = rng.uniform(0.5, 1, 4)
    U = rng.uniform(0, 1, (n, n))
    V = rng.uniform(0, 1, (m, m))
    return Model(A=A, C=C, Q=U @ U.T + 0.1 * np.eye(n), R=V @ V.T + 0.1 * np.eye(m), x0=rng.standard_normal(n),
                 P0=np.eye(n), epoch_length=8, B=np.eye(n))


@pytest.fixture
def make_structured_model():
    """The generator of sys432-style random models, for tests that need several."""
    return random_structured_model


@pytest.fixture
def small_model():
    return random_structured_model(np.random.default_rng(42))
