"""Log-odds and entropy arithmetic shared by the updates and the gains (OctoMap's float32 rules).

p(L), the clamped update, binary entropy, its memo keyed by L, and integer entropy units.
"""

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def entropy_bits(p):
    """Binary entropy in bits; 0 at p = 0 or 1."""
    if p <= 0.0 or p >= 1.0:
        return 0.0
    return -(p * np.log2(p) + (1.0 - p) * np.log2(1.0 - p))


@njit(cache=True, nogil=True)
def probability_of(log_odds):
    """OctoMap's probability(): 1 - 1 / (1 + exp(L)) in double."""
    return 1.0 - 1.0 / (1.0 + np.exp(np.float64(log_odds)))


ENTROPY_CACHE = 4096


def new_entropy_cache(rows):
    """Direct-mapped memos of H(p(L)) keyed by the float32 log-odds value (few distinct ones),
    one row per chunk of the rays (each chunk memoises on its own row)."""
    return np.full((rows, ENTROPY_CACHE), np.nan, dtype=np.float32), np.zeros((rows, ENTROPY_CACHE))


@njit(cache=True, nogil=True)
def memo_index(L):
    """Slot of a float32 log-odds value in the entropy memo (direct-mapped).

    Callers test cache_l[i] == L inline and otherwise fill the slot with
    entropy_bits(probability_of(L)): the value is the same either way. (The test is written
    out at each use because a call passing arrays costs more than the memo saves.)
    """
    return np.int64(abs(np.float64(L)) * 4099.37) & (ENTROPY_CACHE - 1)


ENTROPY_UNITS_PER_BIT = 2.0**32


@njit(cache=True, nogil=True)
def entropy_fixed(h):
    """Entropy in bits as an integer number of 2^-32 bit (rounded), for order-free totals."""
    return np.int64(h * ENTROPY_UNITS_PER_BIT + 0.5)


@njit(cache=True, nogil=True)
def updated(log_odds, delta, lo, hi):
    """One clamped log-odds update in float32, as OctoMap's updateNodeLogOdds."""
    v = log_odds + delta
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v
