"""The report's claims on a hand-made ablation result: each other model's fit against its own
init, and the two fits' gains compared image by image."""

import numpy as np

from nbf.eval.report import claims


def _method(mpjpe):
    a = np.asarray(mpjpe, dtype=np.float64)
    return {"summary": {"mpjpe": float(np.nanmean(a)), "pa_mpjpe": float(np.nanmean(a)) / 2,
                        "pckh": 0.0},
            "mpjpe": a, "pa_mpjpe": a / 2}


def _results(init, fit, o_init, o_fit):
    return {"advocc80": {"metrics": {"init": _method(init), "fit": _method(fit),
                                     "o1:init": _method(o_init), "o1:fit": _method(o_fit)}}}


def _gain_line(lines):
    found = [line for line in lines if "o1's features" in line]
    assert len(found) == 1, lines
    return found[0]


def test_the_gains_of_two_fits_are_compared_per_image():
    init = [300.0, 320.0, 340.0, 360.0]
    fit = [290.0, 300.0, 310.0, 320.0]      # gains -10, -20, -30, -40: mean -25
    o_init = [250.0, 260.0, 270.0, 280.0]   # lower: the search was not aimed at it
    o_fit = [255.0, 275.0, 280.0, 290.0]    # gains +5, +15, +10, +10: mean +10
    lines = claims(_results(init, fit, o_init, o_fit))
    line = _gain_line(lines)
    # per-image differences of the gains: +15, +35, +40, +50 (mean +35); every bootstrap
    # mean lies in [15, 50], so the interval is above zero and the verdict is "less"
    assert "gains less" in line
    assert "+10.0 against -25.0 mm" in line and "difference +35.0 mm" in line
    assert "4 images" in line
    # its own fit against its own init is stated too (+10 mm, raised on every image)
    assert any("o1: 3DNBF fitting raises MPJPE relative to o1: regression init" in x
               for x in lines), lines
    # and the final-MPJPE comparison, which here favours o1 (lower init) though it gains less
    assert any("o1: 3DNBF fitting lowers MPJPE relative to 3DNBF fitting" in x
               for x in lines), lines


def test_equal_gains_in_the_mean_are_not_called_different():
    init = [300.0, 300.0, 300.0, 300.0]
    fit = [290.0, 310.0, 290.0, 310.0]      # gains -10, +10, -10, +10
    o_fit = [310.0, 290.0, 310.0, 290.0]    # gains +10, -10, +10, -10
    line = _gain_line(claims(_results(init, fit, init, o_fit)))
    # differences +20, -20, +20, -20: mean 0, and bootstrap means span -20 … +20
    assert "gains about as much" in line and "difference +0.0 mm" in line


def test_an_image_missing_in_either_model_is_left_out():
    init = [300.0, 320.0, np.nan, 360.0]
    fit = [290.0, 300.0, 330.0, 320.0]
    o_init = [250.0, 260.0, 270.0, 280.0]
    o_fit = [255.0, 275.0, 280.0, 290.0]
    line = _gain_line(claims(_results(init, fit, o_init, o_fit)))
    # the third image has no main-network gain: the mean gains are over the other three
    # (main -10, -20, -40: -23.3; o1 +5, +15, +10: +10.0)
    assert "3 images" in line and "+10.0 against -23.3 mm" in line


def test_the_report_names_the_commit_it_is_told(monkeypatch):
    from nbf.eval.evaluation import git_commit

    monkeypatch.setenv("NBF_COMMIT", "0123abc")
    assert git_commit() == "0123abc"
    monkeypatch.delenv("NBF_COMMIT")
    assert git_commit() != "0123abc"  # the checkout's own (or "unknown" without git)
