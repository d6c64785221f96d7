from itertools import pairwise

import numpy as np
import pytest
from scipy.stats import chisquare

from mtd.schedule import Schedule, ScheduleError


def test_mode_is_a_deterministic_function_of_secret_and_epoch():
    """Two schedules with the same secret agree; another secret gives another sequence."""
    a = Schedule(b"k" * 16, 7, 30, 15)
    b = Schedule(b"k" * 16, 7, 30, 15)
    c = Schedule(b"j" * 16, 7, 30, 15)
    assert [a.mode_of_epoch(e) for e in range(50)] == [b.mode_of_epoch(e) for e in range(50)]
    assert [a.mode_of_epoch(e) for e in range(50)] != [c.mode_of_epoch(e) for e in range(50)]


def test_modes_constant_within_an_epoch():
    """The mode changes only at multiples of N."""
    s = Schedule(b"k" * 16, 7, 30, 15)
    m = s.modes(300)
    assert all(len(set(m[e * 30:(e + 1) * 30])) == 1 for e in range(10))


def test_iid_uniform_frequencies():
    """Epoch modes are uniform over the l modes (chi-square goodness of fit)."""
    s = Schedule(b"u" * 16, 7, 30, 15)
    counts = np.bincount([s.mode_of_epoch(e) for e in range(7000)], minlength=7)
    assert chisquare(counts).pvalue > 1e-3


def test_short_epochs_need_explicit_override():
    """N < 2n is refused unless allow_short_epochs is set."""
    with pytest.raises(ScheduleError, match="recommendation 2"):
        Schedule(b"k" * 16, 7, 20, 15)
    Schedule(b"k" * 16, 7, 20, 15, allow_short_epochs=True)


def test_markov_chain_follows_its_transition_matrix():
    """A Markov schedule's empirical transitions match the transition matrix."""
    P = np.array([[0.1, 0.9], [0.6, 0.4]])
    s = Schedule(b"m" * 16, 2, 30, 15, transition=P)
    seq = [s.mode_of_epoch(e) for e in range(4000)]
    trans = np.zeros((2, 2))
    for a, b in pairwise(seq):
        trans[a, b] += 1
    emp = trans / trans.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(emp, P, atol=0.04)
    # Random access agrees with the sequential walk.
    s2 = Schedule(b"m" * 16, 2, 30, 15, transition=P)
    assert s2.mode_of_epoch(3999) == seq[3999]
    assert s.no_fixed_guess_has_positive_probability()[0]


def test_deterministic_chain_breaks_recommendation_3():
    """A transition of probability 1 is reported as breaking recommendation 3."""
    s = Schedule(b"m" * 16, 2, 30, 15, transition=np.array([[0.0, 1.0], [1.0, 0.0]]))
    assert not s.no_fixed_guess_has_positive_probability()[0]
