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


def test_observation_bounds_limit_each_step():
    cfg = MapUpdateConfig(prior=0.4, obs_min=0.38, obs_max=0.7, clamp_min=None, clamp_max=None)
    m = LogOddsMap(3, cfg)
    m.update(np.arange(3), np.array([0.0, 1.0, 0.5]), np.ones(3))
    # "still here" moves at most l0 - logit(0.38), "gone" at most logit(0.7) - l0; inside the bounds
    # an observation is taken as it is.
    assert m.log_odds[0] == pytest.approx(float(logit(0.38)), abs=1e-5)
    assert m.log_odds[1] == pytest.approx(float(logit(0.7)), abs=1e-5)
    assert m.log_odds[2] == pytest.approx(float(logit(0.5)), abs=1e-5)


def test_bounded_votes_remove_a_point_an_unbounded_filter_keeps():
    # A gone point seen "gone" in 8 frames and confidently "still here" in 4 later ones (what
    # the learned detector does on gone points 10-20 m away): the unbounded update ends on the
    # last votes and keeps it; with bounds each vote counts by its kind, and 8 "gone" outweigh 4.
    votes = np.array([0.99] * 8 + [0.01] * 4)
    plain = LogOddsMap(1, MapUpdateConfig(prior=0.4))
    bounded = LogOddsMap(1, MapUpdateConfig(prior=0.4, obs_min=0.38, obs_max=0.7))
    for p in votes:
        plain.update(np.array([0]), np.array([p]), np.array([1.0]))
        bounded.update(np.array([0]), np.array([p]), np.array([1.0]))
    assert not plain.removed()[0]
    assert bounded.removed()[0]
    # ... and a static point with one stray "gone" among many "still here" votes stays.
    static = LogOddsMap(1, MapUpdateConfig(prior=0.4, obs_min=0.38, obs_max=0.7))
    for p in [0.99] + [0.01] * 30:
        static.update(np.array([0]), np.array([p]), np.array([1.0]))
    assert not static.removed()[0]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"obs_min": 0.4},
        {"obs_max": 0.4},
        {"obs_min": -0.1},
        {"obs_max": 1.1},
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


def test_second_source_update_has_its_own_weight_gate_and_bounds():
    # The pipeline's evidence fusion folds a second detector's observations in with a weight, its
    # own gate and its own bounds; the config's gate and bounds apply only to the first call.
    cfg = MapUpdateConfig(prior=0.4, tau_map=0.1, obs_min=0.38, obs_max=0.7, clamp_min=None, clamp_max=None)
    l0 = float(logit(0.4))
    m = LogOddsMap(3, cfg)
    counted = m.update(
        np.arange(3),
        np.array([0.9, 0.9, 0.05]),
        np.array([0.6, 0.4, 0.9]),
        weight=2.0,
        tau=0.5,
        bounds=(0.0, 1.0),
    )
    assert counted == 2  # confidence 0.4 passes the config's gate (0.1) but not this call's (0.5)
    assert m.log_odds[0] == pytest.approx(l0 + 2.0 * (float(logit(0.9)) - l0), abs=1e-5)  # unbounded
    assert m.log_odds[1] == pytest.approx(l0, abs=1e-6)
    assert m.log_odds[2] == pytest.approx(l0 + 2.0 * (float(logit(0.05)) - l0), abs=1e-5)
    # the defaults are the config's: the same 0.9 is bounded to 0.7 and gated at 0.1
    m2 = LogOddsMap(1, cfg)
    assert m2.update(np.array([0]), np.array([0.9]), np.array([0.2])) == 1
    assert m2.log_odds[0] == pytest.approx(float(logit(0.7)), abs=1e-5)
