"""The optional assignment of interchangeable robots to target points."""

import numpy as np

from skyherd.services.core.assignment import assignment_cost, improve_assignment, initial_assignment


def test_initial_assignment_finds_the_order_of_a_turned_and_moved_copy(rng):
    w = np.exp(2j * np.pi * np.arange(12) / 12) * (1 + 0.3 * np.arange(12) / 12)  # a spiral: one best order
    perm_true = rng.permutation(12)
    z = np.exp(2.5j) * w[perm_true] + (2 - 1j)
    perm = initial_assignment(z, w)
    assert assignment_cost(z, w, perm) < 1e-18 and (perm == perm_true).all()


def test_hysteresis_keeps_the_assignment_until_the_gain_is_clear():
    # Two robots, each nearly halfway between two slots: swapping them is 2 % cheaper.
    w = np.array([0, 1, 10, 11], dtype=complex)
    z = np.array([0.02, 1.0, 10.0, 11.0]) + 0j
    z_swapped_better = z.copy()
    z_swapped_better[0], z_swapped_better[1] = 0.51, 0.49
    base = np.arange(4)
    kept, changed = improve_assignment(z_swapped_better, w, base, hysteresis=0.5)
    assert not changed and (kept == base).all()
    moved, changed = improve_assignment(z_swapped_better, w, base, hysteresis=0.0)
    assert changed and assignment_cost(z_swapped_better, w, moved) < assignment_cost(z_swapped_better, w, base)
