import numpy as np
import pytest

from pipeline.sim.disturbance import SinusoidDisturbance, sinusoid_disturbance, spawned_disturbance


@pytest.mark.parametrize("bound", [0.3, np.array([0.1, 0.2, 0.05])])
def test_disturbance_respects_bound_and_is_seeded(bound):
    d = sinusoid_disturbance(np.random.default_rng(1), draws=50, dim=3, bound=bound, terms=4)
    t = np.linspace(0, 200, 4001)
    values = d(t)  # (draws, T, dim)
    assert values.shape == (50, 4001, 3)
    norm_bound = np.linalg.norm(bound) if np.ndim(bound) else bound
    assert np.all(np.linalg.norm(values, axis=2) <= d.bound[:, None] + 1e-12)
    assert np.all(d.bound <= norm_bound + 1e-12)
    if np.ndim(bound):
        assert np.all(np.abs(values) <= bound + 1e-12)
    # the batched scalar-time call agrees with the array call
    np.testing.assert_allclose(d(t[123]), values[:, 123])
    # derivative bound by finite differences
    rate = np.abs(np.diff(values, axis=1)).max() / (t[1] - t[0])
    assert rate <= d.rate_bound.max() * 1.01
    again = sinusoid_disturbance(np.random.default_rng(1), draws=50, dim=3, bound=bound, terms=4)
    np.testing.assert_array_equal(again(t[:10]), values[:, :10])


def test_take_concat_and_spawned_draws_are_independent_of_batch_size():
    seeds = np.random.SeedSequence(3).spawn(4)
    four = spawned_disturbance(seeds, 2, 0.1, terms=2)
    two = spawned_disturbance(seeds[:2], 2, 0.1, terms=2)
    t = np.linspace(0, 10, 7)
    np.testing.assert_array_equal(four.take(slice(0, 2))(t), two(t))
    joined = SinusoidDisturbance.concat([two, four.take(slice(2, 4))])
    np.testing.assert_array_equal(joined(t), four(t))
