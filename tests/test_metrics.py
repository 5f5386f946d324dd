import math

import numpy as np

from controller.metrics import leg_metrics, prediction_error, sustained_onset


def test_sustained_onset_ignores_short_blips():
    t = np.arange(0, 5, 0.001)
    w = np.zeros_like(t)
    w[(t > 1.0) & (t < 1.3)] = 1.0  # blip shorter than the 1 s sustain
    w[t >= 2.0] = 1.0
    assert sustained_onset(t, w) == t[np.argmax(t >= 2.0)]
    assert sustained_onset(t, np.zeros_like(t)) is None
    # running to the end of the data counts as sustained
    w2 = (t >= 4.5).astype(float)
    assert math.isclose(sustained_onset(t, w2), t[np.argmax(t >= 4.5)])


def test_prediction_error_compares_with_the_future_sample():
    t = np.arange(0, 2, 0.001)
    q = np.sin(2 * np.pi * t)
    perfect = np.sin(2 * np.pi * (t + 0.1))
    assert np.max(np.abs(prediction_error(t, q, perfect, 0.1))) < 1e-9
    assert len(prediction_error(t, q, perfect, 0.1)) == len(t) - 100


def test_leg_metrics_numbers():
    t = np.arange(0, 4, 0.001)
    q = np.full_like(t, 0.1)
    qhat = q + math.radians(1.0)  # constant 1° estimation error
    w = np.ones_like(t)
    m = leg_metrics(t, q, qhat, qhat, w, np.full_like(t, 5.0), 0.1)
    assert m["onset_s"] == 0.0
    assert math.isclose(m["rms_est_deg"], 1.0, rel_tol=1e-9)
    assert math.isclose(m["rms_pred_deg"], 1.0, rel_tol=1e-9)
    assert m["omega_final"] == 5.0
