"""The block bootstrap of ratios of sums: exact on exact data, blocks of time, honest coverage."""

import doctest

import numpy as np

from symslide import bootstrap
from symslide.bootstrap import ratio_of_sums, time_blocks


def test_doctests_run():
    failed, attempted = doctest.testmod(bootstrap)
    assert attempted > 0 and failed == 0


def test_blocks_keep_the_neighbours_of_a_gap_together():
    t = np.arange(0.0, 1.0, 0.01)
    mask = np.zeros(t.size, bool)
    mask[::3] = True  # runs of one sample, gaps of two
    blocks = time_blocks(mask, t, 0.25)
    assert len(blocks) == 4 and sum(b.size for b in blocks) == mask.sum()
    assert all(np.all(mask[b]) for b in blocks)


def test_interval_of_a_mean_covers_the_truth_on_correlated_noise():
    hits = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        x = np.zeros(2000)
        for k in range(1, x.size):  # AR(1), correlation time ~20 samples
            x[k] = 0.95 * x[k - 1] + rng.normal()
        t = 0.01 * np.arange(x.size)
        _, (lo, hi) = ratio_of_sums(x, np.ones(x.size), time_blocks(np.ones(x.size, bool), t, 1.0),
                                    rng, n_boot=400)
        hits.append(lo <= 0.0 <= hi)
    assert np.mean(hits) >= 0.8
