"""Shared fixtures: tiny seeded surveys from the built-in simulator."""

from __future__ import annotations

import pytest

from bathyslam.config import config_from_dict
from bathyslam.sim.simulate import simulate

TINY = {
    "deep": {"trajectory": {"n_lines": 2, "line_length_m": 300.0,
                            "cross_line_headings_deg": [90.0]},
             "terrain": {"margin_m": 120.0}},
    "shallow": {"trajectory": {"n_lines": 2, "line_length_m": 40.0,
                               "cross_line_headings_deg": [90.0]},
                "terrain": {"margin_m": 20.0}},
}
CLEAN_MBES = {"range_noise_frac": 0.0, "dropout_prob": 0.0, "outlier_prob": 0.0,
              "refraction_bias_frac": 0.0, "attitude_latency_s": 0.0}


def tiny_config(preset: str = "deep", seed: int = 3, **simulation):
    """A small survey config of the given preset; keyword args override `simulation` keys."""
    sim = {"preset": preset, **TINY[preset]}
    for key, value in simulation.items():
        sim[key] = {**sim.get(key, {}), **value} if isinstance(value, dict) else value
    d = 100.0 if preset == "deep" else 10.0
    return config_from_dict({"seed": seed, "simulation": sim,
                             "submaps": {"keyframe_spacing_m": d / 5, "crop_half_size_m": d}})


@pytest.fixture(scope="session")
def tiny_deep():
    cfg = tiny_config("deep")
    return simulate(cfg.simulation, cfg.seed, name="tiny_deep")


@pytest.fixture(scope="session")
def tiny_clean():
    """Deep and shallow tiny surveys with every MBES error switched off."""
    out = {}
    for preset in ("deep", "shallow"):
        cfg = tiny_config(preset, mbes=CLEAN_MBES)
        out[preset] = simulate(cfg.simulation, cfg.seed, name=f"clean_{preset}")
    return out
