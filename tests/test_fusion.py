"""The fused scenario score: logistic fit against scikit-learn, metadata round trip, and its use in
decode_outputs."""

from __future__ import annotations

import numpy as np
import pytest

from model.fusion import FUSION_FEATURES, UNFITTED, Combiner, combiner_from_metadata, fit_combiner


def _rows(rng, n):
    x = rng.normal(size=(n, len(FUSION_FEATURES)))
    x[:, 4] = 2.0  # constant on the fitting windows: nothing to learn
    logit = 1.5 * x[:, 0] - 2.0 * x[:, 1] + 0.5 * x[:, 2] - 1.0
    y = rng.random(n) < 1 / (1 + np.exp(-logit))
    return [dict(zip(FUSION_FEATURES, r, strict=True)) for r in x], y, x


def test_fit_matches_scikit_learn_and_zeroes_constant_features():
    from sklearn.linear_model import LogisticRegression

    rng = np.random.default_rng(0)
    rows, y, x = _rows(rng, 4000)
    l2 = 0.05
    comb = fit_combiner(rows, y, l2=l2)
    assert comb.weights[4] == 0.0 and comb.calibrated
    z = (x[:, :4] - x[:, :4].mean(0)) / x[:, :4].std(0)
    ref = LogisticRegression(C=1.0 / (l2 * len(y)), tol=1e-10, max_iter=1000).fit(z, y)
    np.testing.assert_allclose(comb.weights[:4], ref.coef_[0], rtol=1e-4, atol=1e-5)
    assert comb.bias == pytest.approx(ref.intercept_[0], abs=1e-5)
    p = np.array([comb.probability(r) for r in rows[:50]])
    np.testing.assert_allclose(p, ref.predict_proba(z[:50])[:, 1], atol=1e-5)


def test_metadata_round_trip_and_errors():
    rng = np.random.default_rng(1)
    rows, y, _ = _rows(rng, 500)
    comb = fit_combiner(rows, y, fitted_on="test")
    back = combiner_from_metadata({"combiner": comb.to_json()})
    assert back == comb
    assert combiner_from_metadata({}) is UNFITTED
    with pytest.raises(ValueError, match="malformed"):
        Combiner.from_json('{"features": ["nope"], "mean": [0], "scale": [1], "weights": [1], "bias": 0}')
    with pytest.raises(ValueError, match="both classes"):
        fit_combiner(rows[:10], np.zeros(10, bool))
    bad = [dict(r) for r in rows]
    bad[3]["risk_peak"] = float("nan")
    with pytest.raises(ValueError, match="risk_peak"):
        fit_combiner(bad, y)


def test_probability_is_monotone_in_a_positively_weighted_feature():
    comb = Combiner(features=("pred_conflict", "last_inv_ttc"), mean=(0.1, 0.2), scale=(0.3, 0.4),
                    weights=(2.0, 1.0), bias=-3.0)
    base = {"pred_conflict": 0.0, "last_inv_ttc": 0.5}
    ps = [comb.probability({**base, "pred_conflict": v}) for v in (0.0, 0.2, 0.5, 1.0)]
    assert all(b > a for a, b in zip(ps, ps[1:], strict=False)) and 0 < ps[0] < ps[-1] < 1
    assert comb.probability({"pred_conflict": 1e6, "last_inv_ttc": 0}) == pytest.approx(1.0)
