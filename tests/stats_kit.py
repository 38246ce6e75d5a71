"""Shared test kit: the statistics' references, written out plainly or (scipy's) imported on first use."""

import numpy as np


def scipy_wilcoxon(*args, **options):
    """scipy.stats.wilcoxon, the oracle of our signed-rank p-values; imported when first called, since
    importing scipy.stats costs each pytest worker's collection over a second."""
    from scipy.stats import wilcoxon

    return wilcoxon(*args, **options)


def pava_reference(y, w):
    """Pool adjacent violators by hand: merge neighbouring blocks while a later mean is below an earlier."""
    blocks = [[float(v), float(wt), 1] for v, wt in zip(y, w)]  # mean, weight, points
    i = 0
    while i < len(blocks) - 1:
        if blocks[i][0] > blocks[i + 1][0]:
            (m1, w1, c1), (m2, w2, c2) = blocks[i], blocks[i + 1]
            blocks[i : i + 2] = [[(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2, c1 + c2]]
            i = max(i - 1, 0)
        else:
            i += 1
    return np.concatenate([[m] * c for m, _, c in blocks])
