"""The log-odds map update (paper Eq. 10) on hand-made observation sequences."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.detect.map_update import LogOddsMap, MapUpdateConfig, logit, sigmoid


def test_prior_and_never_observed_point_is_kept():
    m = LogOddsMap(3, MapUpdateConfig(prior=0.4))
    assert np.allclose(m.log_odds, np.log(0.4 / 0.6))
    # observe only point 0, confidently gone, three times
    for _ in range(3):
        m.update(np.array([0]), np.array([0.9]), np.array([1.0]))
    assert m.removed().tolist() == [True, False, False]
    assert np.allclose(m.posterior()[1:], 0.4)
    assert m.observed().tolist() == [True, False, False]


def test_step_is_logit_minus_prior_exactly():
    cfg = MapUpdateConfig(prior=0.3, clamp_min=None, clamp_max=None)
    m = LogOddsMap(1, cfg)
    l0 = float(logit(0.3))
    m.update(np.array([0]), np.array([0.8]), np.array([0.9]))
    m.update(np.array([0]), np.array([0.6]), np.array([0.9]))
    expected = l0 + (logit(0.8) - l0) + (logit(0.6) - l0)
    assert m.log_odds[0] == pytest.approx(float(expected), abs=1e-5)
    assert m.posterior()[0] == pytest.approx(float(sigmoid(expected)), abs=1e-6)


def test_repeated_confident_gone_removes_but_one_weak_does_not():
    m = LogOddsMap(2, MapUpdateConfig(prior=0.4))
    m.update(np.array([0, 1]), np.array([0.45, 0.8]), np.array([1.0, 1.0]))
    # p slightly above the prior: evidence, but not enough for P(gone) > 0.5 yet
    assert not m.removed()[0]
    assert m.removed()[1]
    for _ in range(5):
        m.update(np.array([0]), np.array([0.45]), np.array([1.0]))
    assert m.removed()[0]


def test_low_confidence_observations_are_ignored():
    m = LogOddsMap(1, MapUpdateConfig(prior=0.4, tau_map=0.5))
    for _ in range(20):
        counted = m.update(np.array([0]), np.array([0.99]), np.array([0.5]))  # not > tau_map
        assert counted == 0
    assert not m.removed()[0]
    assert not m.observed()[0]
    assert m.posterior()[0] == pytest.approx(0.4)


def test_clamping_lets_a_point_come_back():
    cfg = MapUpdateConfig(prior=0.4, clamp_min=-2.0, clamp_max=2.0)
    m = LogOddsMap(1, cfg)
    for _ in range(50):  # long "gone" streak saturates at clamp_max
        m.update(np.array([0]), np.array([0.95]), np.array([1.0]))
    assert m.log_odds[0] == pytest.approx(2.0)
    assert m.removed()[0]
    for _ in range(2):  # the thing is seen again: two confident "still here" observations
        m.update(np.array([0]), np.array([0.1]), np.array([1.0]))
    assert not m.removed()[0]

    # without clamping the same evidence is not enough to bring it back
    free = LogOddsMap(1, MapUpdateConfig(prior=0.4, clamp_min=None, clamp_max=None))
    for _ in range(50):
        free.update(np.array([0]), np.array([0.95]), np.array([1.0]))
    for _ in range(2):
        free.update(np.array([0]), np.array([0.1]), np.array([1.0]))
    assert free.removed()[0]


def test_vectorized_update_touches_only_given_points_and_validates():
    m = LogOddsMap(5)
    m.update(np.array([1, 3]), np.array([0.9, 0.1]), np.array([1.0, 1.0]))
    changed = m.log_odds != np.float32(m.l0)
    assert changed.tolist() == [False, True, False, True, False]
    with pytest.raises(ValueError):
        m.update(np.array([0, 1]), np.array([0.5]), np.array([1.0, 1.0]))
    assert m.update(np.array([], dtype=np.int64), np.array([]), np.array([])) == 0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"prior": 0.6},
        {"prior": 0.0},
        {"tau_map": 1.5},
        {"clamp_min": 1.0, "clamp_max": 0.5},
        {"clamp_min": 0.5},
    ],
)
def test_bad_options_rejected(kwargs):
    with pytest.raises(ValueError):
        MapUpdateConfig(**kwargs)
