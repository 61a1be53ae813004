"""minivitrl.experiment.stats against hand-computed values, scipy, and limiting cases."""
import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from minivitrl import stats


def test_iqm_is_the_mean_of_the_middle_half():
    x = np.array([[100.0, 1.0], [2.0, 3.0], [4.0, 5.0], [6.0, -50.0]])  # 8 values
    assert stats.iqm(x) == pytest.approx(np.mean([2, 3, 4, 5]))  # drops -50, 1 and 6, 100
    assert stats.iqm(np.full((3, 4), 7.0)) == 7.0


def test_normalize_maps_random_to_0_and_best_to_1_per_task():
    scores = np.array([[10.0, 300.0], [110.0, 500.0]])
    out = stats.normalize(scores, low=np.array([10.0, 100.0]), high=np.array([110.0, 900.0]))
    np.testing.assert_allclose(out, [[0.0, 0.25], [1.0, 0.5]])


def test_probability_of_improvement_by_hand_and_against_mann_whitney():
    x, y = np.array([[1.0], [2.0]]), np.array([[0.0], [3.0]])
    assert stats.probability_of_improvement(x, y, reps=100)[0] == 0.5  # 1>0, 2>0 of 4 pairs
    assert stats.probability_of_improvement([[1.0]], [[1.0]], reps=100)[0] == 0.5  # a tie counts half
    assert stats.probability_of_improvement([[5.0], [6.0]], [[1.0], [2.0]], reps=100) == (1.0, 1.0, 1.0)
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(5, 3)).round(1), rng.normal(0.5, size=(4, 3)).round(1)  # ties included
    u = [mannwhitneyu(x[:, t], y[:, t], alternative="greater").statistic / 20 for t in range(3)]
    p = stats.probability_of_improvement(x, y, reps=100)[0]
    assert p == pytest.approx(np.mean(u))  # rliable's definition: U / (n m), mean over tasks
    assert p + stats.probability_of_improvement(y, x, reps=100)[0] == pytest.approx(1.0)


def test_probability_of_improvement_needs_the_same_tasks():
    with pytest.raises(ValueError, match="same tasks"):
        stats.probability_of_improvement(np.zeros((2, 3)), np.zeros((2, 2)))


def test_bootstrap_is_reproducible_with_its_seed_and_brackets_the_estimate():
    x = np.random.default_rng(0).normal(size=(5, 4))
    a = stats.stratified_bootstrap(x, reps=2000, seed=7)
    assert a == stats.stratified_bootstrap(x, reps=2000, seed=7)
    assert a != stats.stratified_bootstrap(x, reps=2000, seed=8)
    point, lo, hi = a
    assert point == pytest.approx(stats.iqm(x)) and lo < point < hi
    p = stats.probability_of_improvement(x, x + 0.3, reps=2000, seed=1)
    assert p == stats.probability_of_improvement(x, x + 0.3, reps=2000, seed=1)
    assert p[1] <= p[0] <= p[2]


def test_bootstrap_resamples_within_tasks_only():
    """Task A's runs are all 0, task B's all 1: every stratified resample keeps 2 zeros and
    2 ones (IQM 0.5 exactly), which an unstratified resample of the 4 values would not."""
    x = np.array([[0.0, 1.0], [0.0, 1.0]])
    assert stats.stratified_bootstrap(x, statistic=np.mean, reps=500, seed=0) == (0.5, 0.5, 0.5)
    # With spread inside a task the interval opens, and more seeds narrow it.
    rng = np.random.default_rng(0)
    widths = []
    for n in (10, 100):
        _, lo, hi = stats.stratified_bootstrap(rng.normal(size=(n, 2)), statistic=np.mean, reps=4000)
        widths.append(hi - lo)
    assert widths[1] < widths[0] / 2


def test_separable_by_chance():
    # complete separation by chance: 1/C(2n, n) per task; decided only below 2.5 %
    assert stats.separable_by_chance(2, 1) and stats.separable_by_chance(3, 1)  # 1/6, 1/20
    assert not stats.separable_by_chance(4, 1)                                 # 1/70
    assert stats.separable_by_chance(2, 2) and not stats.separable_by_chance(2, 3)  # 1/36, 1/216
    assert not stats.separable_by_chance(5, 6)
