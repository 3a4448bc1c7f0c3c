"""Unit tests of benchmarks/compare/stats.py (IQM, sample SD, stratified bootstrap
intervals, probability of improvement, performance profiles).
Run: .venv/bin/python -m unittest discover -s benchmarks/compare -p 'test_*.py'
"""
import math
import sys
import unittest
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import stats  # noqa: E402


class IqmTest(unittest.TestCase):
    def test_known_arrays(self):
        # 8 values: the middle 50 % are 3, 4, 5, 6.
        self.assertAlmostEqual(stats.iqm([1, 2, 3, 4, 5, 6, 7, 100]), 4.5)
        # 5 values: one trimmed from each end (int(0.25 · 5) = 1).
        self.assertAlmostEqual(stats.iqm([10, 0, 3, 1000, 2]), 5.0)
        # below 4 values nothing is trimmed: the mean.
        self.assertAlmostEqual(stats.iqm([1, 2, 6]), 3.0)
        # order does not matter; an outlier does not move it.
        self.assertAlmostEqual(stats.iqm([100, 7, 6, 5, 4, 3, 2, 1]), stats.iqm([1e9, 7, 6, 5, 4, 3, 2, 1]))

    def test_axis(self):
        x = np.array([[1, 2, 3, 4], [10, 20, 30, 40]], dtype=float)
        np.testing.assert_allclose(stats.iqm(x, axis=1), [2.5, 25.0])


class SampleSdTest(unittest.TestCase):
    def test_ddof_one(self):
        self.assertAlmostEqual(stats.sample_sd([2, 4, 4, 4, 5, 5, 7, 9]), math.sqrt(32 / 7))
        self.assertAlmostEqual(stats.sample_sd([1, 3]), math.sqrt(2))
        self.assertTrue(math.isnan(stats.sample_sd([5])))


class BootstrapTest(unittest.TestCase):
    def test_ci_contains_point(self):
        rng = np.random.default_rng(1)
        for n in (2, 3, 5, 10):
            x = rng.normal(500, 100, size=n)
            point, low, high = stats.iqm_ci(x)
            self.assertAlmostEqual(point, float(stats.iqm(x)))
            self.assertLessEqual(low, point)
            self.assertLessEqual(point, high)
            self.assertLess(low, high)

    def test_stratified_over_tasks(self):
        tasks = [np.array([1.0, 2, 3, 4, 5]), np.array([0.1, 0.2, 0.3])]
        point, low, high = stats.iqm_ci(tasks)
        self.assertAlmostEqual(point, float(stats.iqm(np.concatenate(tasks))))
        self.assertTrue(low <= point <= high)

    def test_deterministic(self):
        x = [3.0, 1, 4, 1, 5, 9, 2, 6]
        self.assertEqual(stats.iqm_ci(x), stats.iqm_ci(x))

    def test_one_run_has_no_interval(self):
        point, low, high = stats.iqm_ci([7.0])
        self.assertEqual(point, 7.0)
        self.assertTrue(math.isnan(low) and math.isnan(high))
        self.assertEqual(stats.fmt_ci(point, low, high), "7.0")

    def test_curve(self):
        runs = np.array([[0, 1, 2], [0, 2, 4], [0, 3, 6]], dtype=float)
        point, low, high = stats.iqm_curve_ci(runs)
        np.testing.assert_allclose(point, [0, 2, 4])
        self.assertTrue(np.all(low <= point) and np.all(point <= high))


class ImprovementTest(unittest.TestCase):
    def test_separated(self):
        x, y = [10.0, 11, 12, 13, 14], [1.0, 2, 3, 4, 5]
        self.assertEqual(stats.probability_of_improvement(x, y), 1.0)
        self.assertEqual(stats.probability_of_improvement(y, x), 0.0)
        point, low, high = stats.probability_of_improvement_ci(x, y)
        self.assertEqual((point, low, high), (1.0, 1.0, 1.0))

    def test_identical(self):
        x = [1.0, 2, 3, 4, 5]
        self.assertEqual(stats.probability_of_improvement(x, x), 0.5)
        self.assertEqual(stats.probability_of_improvement([3.0, 3, 3], [3.0, 3]), 0.5)
        point, low, high = stats.probability_of_improvement_ci(x, list(x))
        self.assertEqual(point, 0.5)
        self.assertTrue(low <= 0.5 <= high)

    def test_mann_whitney_definition(self):
        x, y = [1.0, 4, 6], [2.0, 3, 5, 7]
        # pairs with x > y: 4>2, 4>3, 6>2, 6>3, 6>5 = 5 of 12.
        self.assertAlmostEqual(stats.probability_of_improvement(x, y), 5 / 12)

    def test_averaged_over_tasks(self):
        p = stats.probability_of_improvement([[10.0, 11], [0.0, 1]], [[1.0, 2], [5.0, 6]])
        self.assertAlmostEqual(p, 0.5)
        point, low, high = stats.probability_of_improvement_ci([[10.0, 11], [0.0, 1]], [[1.0, 2], [5.0, 6]])
        self.assertEqual((point, low, high), (0.5, 0.5, 0.5))


class ProfileTest(unittest.TestCase):
    def test_fraction_above(self):
        taus = [0.0, 0.25, 0.5, 1.0]
        frac, low, high = stats.performance_profile([np.array([0.1, 0.3, 0.6, 0.9])], taus)
        np.testing.assert_allclose(frac, [1.0, 0.75, 0.5, 0.0])
        self.assertTrue(np.all(low <= frac) and np.all(frac <= high))

    def test_mean_over_tasks(self):
        frac, _, _ = stats.performance_profile([np.array([0.2, 0.8]), np.array([0.9, 0.95, 0.99])], [0.5])
        np.testing.assert_allclose(frac, [(0.5 + 1.0) / 2])


if __name__ == "__main__":
    unittest.main()
