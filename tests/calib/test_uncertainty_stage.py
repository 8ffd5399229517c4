"""The uncertainty stage bootstraps the estimate the hand-eye fit used, without recomputing per-frame poses."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from test_uncertainty import draw  # beside this file

from surgcalib.calib import pnp
from surgcalib.calib.config import CalibConfig
from surgcalib.calib.select import Candidate
from surgcalib.calib.stages import fit_candidate, stage_uncertainty
from surgcalib.calib.state import ArmState


def test_the_returned_baseline_is_bootstrapped_without_rerunning_epnp(monkeypatch):
    _, problem = draw(np.random.default_rng(0))
    cfg = CalibConfig().updated({"method": "surgcalib", "uncertainty": {"n_boot": 20}})
    ctx = SimpleNamespace(cfg=cfg, p_base=problem.p_base, inputs=SimpleNamespace(arm="PSM1"),
                          axes_base=lambda: None)
    st = ArmState(selection={"returned": "pnp-kabsch"})
    baseline = Candidate("pnp-kabsch", problem.p_cam, problem.candidates)
    fit_candidate(ctx, st, baseline)

    def no_epnp(*a, **k):
        raise AssertionError("the uncertainty stage re-ran per-frame EPnP")

    monkeypatch.setattr(pnp, "pnp_init", no_epnp)
    stage_uncertainty(ctx, st)
    np.testing.assert_array_equal(st.uncertainty.problem.p_cam, baseline.p_cam)
    np.testing.assert_allclose(st.uncertainty.T_cam_base, st.fit.T_cam_base)
    assert st.timings["uncertainty"] == st.uncertainty.seconds


def test_the_stage_claims_the_configured_shared_error():
    _, problem = draw(np.random.default_rng(1))
    sizes = {"shared_offset_mm": 0.7, "shared_warp_mm": 0.2, "shared_axis_deg": 2.0}
    out = {}
    for name, unc in (("default", {}), ("set", sizes), ("none", {"shared_offset_mm": 0, "shared_warp_mm": 0})):
        cfg = CalibConfig().updated({"method": "surgcalib", "uncertainty": {"n_boot": 30, **unc}})
        ctx = SimpleNamespace(cfg=cfg, p_base=problem.p_base, inputs=SimpleNamespace(arm="PSM1"),
                              axes_base=lambda: None)
        st = ArmState(selection={"returned": "surgcalib"})
        fit_candidate(ctx, st, Candidate("surgcalib", problem.p_cam, problem.candidates))
        stage_uncertainty(ctx, st)
        out[name] = st.uncertainty.to_dict()
    assert out["set"]["shared"] == {"offset_mm": 0.7, "warp_mm": 0.2, "axis_deg": 2.0}
    d = CalibConfig().uncertainty
    assert out["default"]["shared"] == {"offset_mm": d.shared_offset_mm, "warp_mm": d.shared_warp_mm,
                                        "axis_deg": d.shared_axis_deg}
    # the shared offset widens the translation interval beyond the bootstrap's
    assert out["none"]["translation_mm"]["95"] < out["set"]["translation_mm"]["95"]
    assert np.trace(out["none"]["shared_covariance"]) == 0
