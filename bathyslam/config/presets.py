"""Simulator presets: values a config does not set come from here.

`deep` is Antarctica-like (AUV at constant altitude over 150-300 m of water, rugged relief);
`shallow` is a river or lake surveyed by a surface boat (3-15 m, gentle, few features);
`glacial`, `plain` and `bag` are the other terrain families (docs/simulator.md).
Sensor quality `good` is a navigation-grade AUV (~0.1 % of distance), `poor` a low-cost one
(~1-2 %); the reasoning behind each number is in docs/simulator.md.
"""

from __future__ import annotations

import copy
from typing import Any


def deep_merge(base: dict, override: dict) -> dict:
    """Return `base` updated recursively with `override` (override wins; inputs untouched)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


SURVEY_PRESETS: dict[str, dict[str, Any]] = {
    "deep": {
        "terrain": {
            "resolution_m": 1.0,
            "margin_m": 250.0,
            "base_depth_m": -225.0,
            "depth_limits_m": (-300.0, -150.0),
            "regional_slope": 0.02,
            "fractal_std_m": 10.0,
            "fractal_beta": 3.3,
            "fractal_max_wavelength_m": 2500.0,
            "fractal_contrast": 0.5,
            "ridges_per_km2": 1.5,
            "ridge_height_m": (8.0, 30.0),
            "ridge_length_m": (300.0, 1200.0),
            "ridge_width_m": (25.0, 100.0),
            "mounds_per_km2": 4.0,
            "mound_height_m": (3.0, 15.0),
            "mound_radius_m": (15.0, 70.0),
            "pockmarks_per_km2": 6.0,
            "pockmark_depth_m": (1.0, 6.0),
            "pockmark_radius_m": (5.0, 25.0),
            "roughness_patches_per_km2": 4.0,
            "patch_radius_m": (80.0, 300.0),
            "patch_roughness_m": (0.3, 2.5),
            "boulder_fields_per_km2": 2.5,
            "boulders_per_field": 120,
            "boulder_field_radius_m": (40.0, 120.0),
            "boulder_height_m": (0.5, 2.5),
            "boulder_radius_m": (1.5, 4.0),
            "ripple_fields_per_km2": 2.5,
            "ripple_field_radius_m": (80.0, 250.0),
            "ripple_wavelength_m": (8.0, 30.0),
            "ripple_height_m": (0.3, 1.5),
        },
        "trajectory": {
            "vehicle": "auv",
            "n_lines": 5,
            "line_length_m": 1200.0,
            "line_spacing_m": 150.0,
            "line_heading_deg": 0.0,
            "cross_line_headings_deg": [90.0, 45.0],
            "speed_mps": 2.0,
            "speed_variation": 0.05,
            "turn_radius_m": 40.0,
            "altitude_m": 60.0,
            "altitude_smoothing_s": 60.0,
            "roll_amplitude_deg": 1.5,
            "roll_period_s": 12.0,
            "pitch_amplitude_deg": 1.0,
            "pitch_period_s": 20.0,
            "heave_amplitude_m": 0.0,
        },
        "mbes": {
            "swath_deg": 120.0,
            "n_beams": 256,
            "ping_rate_hz": 1.0,
            "max_range_m": 400.0,
            "range_noise_frac": 0.002,
            "dropout_prob": 0.02,
            "outlier_prob": 0.001,
            "refraction_bias_frac": 0.002,
            "attitude_latency_s": 0.01,
        },
        "sensors": {"imu_rate_hz": 50.0, "dvl_rate_hz": 5.0, "depth_rate_hz": 2.0},
    },
    "shallow": {
        "terrain": {
            "resolution_m": 0.2,
            "margin_m": 40.0,
            "base_depth_m": -9.0,
            "depth_limits_m": (-15.0, -3.0),
            "regional_slope": 0.01,
            "fractal_std_m": 1.2,
            "fractal_beta": 3.6,
            "fractal_max_wavelength_m": 300.0,
            "fractal_contrast": 0.5,
            "ridges_per_km2": 16.0,
            "ridge_height_m": (0.5, 1.5),
            "ridge_length_m": (30.0, 100.0),
            "ridge_width_m": (5.0, 15.0),
            "mounds_per_km2": 50.0,
            "mound_height_m": (0.3, 1.0),
            "mound_radius_m": (3.0, 10.0),
            "pockmarks_per_km2": 80.0,
            "pockmark_depth_m": (0.3, 1.0),
            "pockmark_radius_m": (1.5, 5.0),
            "roughness_patches_per_km2": 160.0,
            "patch_radius_m": (10.0, 40.0),
            "patch_roughness_m": (0.02, 0.12),
            "boulder_fields_per_km2": 50.0,
            "boulders_per_field": 40,
            "boulder_field_radius_m": (5.0, 12.0),
            "boulder_height_m": (0.2, 0.8),
            "boulder_radius_m": (0.3, 1.0),
            "ripple_fields_per_km2": 130.0,
            "ripple_field_radius_m": (15.0, 50.0),
            "ripple_wavelength_m": (1.5, 8.0),
            "ripple_height_m": (0.05, 0.4),
        },
        "trajectory": {
            "vehicle": "surface",
            "n_lines": 8,
            "line_length_m": 150.0,
            "line_spacing_m": 12.0,
            "line_heading_deg": 0.0,
            "cross_line_headings_deg": [90.0, 45.0],
            "speed_mps": 1.5,
            "speed_variation": 0.08,
            "turn_radius_m": 5.0,
            "altitude_m": 9.0,
            "altitude_smoothing_s": 10.0,
            "roll_amplitude_deg": 3.0,
            "roll_period_s": 5.0,
            "pitch_amplitude_deg": 1.5,
            "pitch_period_s": 7.0,
            "heave_amplitude_m": 0.1,
        },
        "mbes": {
            "swath_deg": 120.0,
            "n_beams": 128,
            "ping_rate_hz": 5.0,
            "max_range_m": 60.0,
            "range_noise_frac": 0.002,
            "dropout_prob": 0.02,
            "outlier_prob": 0.001,
            "refraction_bias_frac": 0.002,
            "attitude_latency_s": 0.01,
        },
        "sensors": {"imu_rate_hz": 50.0, "dvl_rate_hz": 5.0, "depth_rate_hz": 2.0},
    },
}

def _variant(base: str, terrain: dict[str, Any], **sections: dict[str, Any]) -> dict[str, Any]:
    """A preset that differs from `base` in its seabed (and the sections given)."""
    return deep_merge(SURVEY_PRESETS[base], {"terrain": terrain, **sections})


_NO_FEATURES = {"ridges_per_km2": 0.0, "mounds_per_km2": 0.0, "pockmarks_per_km2": 0.0,
                "roughness_patches_per_km2": 0.0, "boulder_fields_per_km2": 0.0,
                "ripple_fields_per_km2": 0.0}

# glacial/tectonic: subdued relief crossed by long parallel lineations (one ice-flow direction),
# iceberg ploughmarks in any direction and a few fault scarps; along a lineation every place
# looks alike, which is what makes it hard
SURVEY_PRESETS["glacial"] = _variant("deep", _NO_FEATURES | {
    "fractal_std_m": 4.0, "fractal_beta": 3.6, "ridges_per_km2": 0.3,
    "mounds_per_km2": 0.5, "boulder_fields_per_km2": 1.0, "boulders_per_field": 40,
    "roughness_patches_per_km2": 2.0, "patch_roughness_m": (0.1, 0.8),
    "lineations_per_km2": 15.0, "ploughmarks_per_km2": 5.0, "scarps_per_km2": 0.5})
# a sediment plain: smooth, low relief, faint sand waves near the sonar's noise, rare features
SURVEY_PRESETS["plain"] = _variant("deep", _NO_FEATURES | {
    "fractal_std_m": 1.5, "fractal_beta": 4.0, "fractal_max_wavelength_m": 3000.0,
    "fractal_contrast": 0.3, "regional_slope": 0.003,
    "mounds_per_km2": 0.3, "mound_height_m": (0.5, 2.0), "mound_radius_m": (20.0, 60.0),
    "pockmarks_per_km2": 0.5, "pockmark_depth_m": (0.3, 1.5),
    "roughness_patches_per_km2": 3.0, "patch_roughness_m": (0.05, 0.3),
    "ripple_fields_per_km2": 6.0, "ripple_field_radius_m": (150.0, 400.0),
    "ripple_wavelength_m": (20.0, 80.0), "ripple_height_m": (0.2, 0.8)})
# a real seabed grid under a surface vessel (terrain.grid_path, e.g. the NAVO BAG, 51-53 m
# deep): lines along the grid's rotated survey area, nothing added to the seabed; a calm sea
# (0.5 deg roll, 5 cm heave), as a survey of centimetre relief needs: in the shallow preset's
# swell the AHRS's roll error (0.1-0.2 deg, 15-30 cm at the swath's edge) stripes every ping
SURVEY_PRESETS["bag"] = _variant(
    "deep", _NO_FEATURES | {"resolution_m": 2.0, "margin_m": 100.0, "base_depth_m": -52.0,
                            "depth_limits_m": (-80.0, -30.0), "patch_roughness_m": (0.0, 0.0)},
    trajectory={"vehicle": "surface", "n_lines": 7, "line_length_m": 1600.0,
                "line_spacing_m": 140.0, "line_heading_deg": 15.0, "speed_mps": 2.5,
                "turn_radius_m": 30.0, "altitude_m": 52.0, "roll_amplitude_deg": 0.5,
                "roll_period_s": 6.0, "pitch_amplitude_deg": 0.3, "pitch_period_s": 8.0,
                "heave_amplitude_m": 0.05},
    mbes={"max_range_m": 250.0, "range_noise_frac": 0.001})

SENSOR_QUALITY: dict[str, dict[str, Any]] = {
    "good": {
        "gyro_noise_dps": 0.003,
        "gyro_bias_dps": 0.0005,
        "accel_noise_mps2": 0.005,
        "accel_bias_mps2": 0.001,
        "mag_field_ut": 50.0,
        "mag_dip_deg": 60.0,
        "mag_noise_ut": 0.05,
        "mag_bias_ut": 0.02,
        "dvl_noise_mps": 0.003,
        "dvl_scale_error": 0.0005,
        "dvl_dropout_per_hour": 1.0,
        "dvl_dropout_mean_s": 10.0,
        "depth_noise_m": 0.02,
        "depth_bias_m": 0.01,
    },
    "poor": {
        "gyro_noise_dps": 0.05,
        "gyro_bias_dps": 0.02,
        "accel_noise_mps2": 0.05,
        "accel_bias_mps2": 0.02,
        "mag_field_ut": 50.0,
        "mag_dip_deg": 60.0,
        "mag_noise_ut": 0.3,
        "mag_bias_ut": 0.8,
        "dvl_noise_mps": 0.01,
        "dvl_scale_error": 0.01,
        "dvl_dropout_per_hour": 6.0,
        "dvl_dropout_mean_s": 40.0,
        "depth_noise_m": 0.1,
        "depth_bias_m": 0.05,
    },
}

# Navigation error families (docs/simulator.md): each one's dominant error at two drift levels,
# over the `quality` preset's sensor noise. A model of the navigation fitted to one of them is
# a result about that one: the graph's heading and DVL terms are chosen on some families and
# reported on the others (benchmarks/results/error_models.md).
_INS_GOOD = {"heading_source": "ins", "ins_heading_sigma_deg": 0.05,
             "ins_heading_walk_deg_per_sqrt_h": 0.1}
NAVIGATION_FAMILIES: dict[str, dict[str, dict[str, Any]]] = {
    # a magnetic compass through the AHRS: hard iron makes the heading error depend on the
    # heading (deviation); 0.8 uT in a 25 uT horizontal field is up to ~1.8 deg
    "compass": {"mild": {"heading_source": "compass", "mag_bias_ut": 0.3, "dvl_scale_error": 0.003},
                "strong": {"heading_source": "compass", "mag_bias_ut": 0.8,
                           "dvl_scale_error": 0.01}},
    # an INS's heading: a random walk from its alignment at the start (a navigation-grade FOG
    # INS; a lower-grade one whose gyro bias wanders)
    "gyro": {"mild": {"heading_source": "ins", "ins_heading_sigma_deg": 0.1,
                      "ins_heading_walk_deg_per_sqrt_h": 0.7, "dvl_scale_error": 0.002},
             "strong": {"heading_source": "ins", "ins_heading_sigma_deg": 0.5,
                        "ins_heading_walk_deg_per_sqrt_h": 2.5, "dvl_scale_error": 0.002}},
    # a constant DVL scale error (a wrong sound speed at the transducer, a miscalibration)
    "dvl_scale": {"mild": {**_INS_GOOD, "dvl_scale_error": 0.0, "dvl_scale_offset": 0.005},
                  "strong": {**_INS_GOOD, "dvl_scale_error": 0.0, "dvl_scale_offset": 0.02}},
    # a drifting one (sound speed changing with the water mass, bottom versus water track)
    "dvl_drift": {"mild": {**_INS_GOOD, "dvl_scale_error": 0.002,
                           "dvl_scale_walk_per_sqrt_h": 0.005},
                  "strong": {**_INS_GOOD, "dvl_scale_error": 0.002,
                             "dvl_scale_walk_per_sqrt_h": 0.02}},
    # the DVL's axes turned from the INS's about the vertical (an uncalibrated mounting): the
    # track turns from the heading, the soundings do not
    "misalignment": {"mild": {**_INS_GOOD, "dvl_scale_error": 0.002, "dvl_misalignment_deg": 0.5},
                     "strong": {**_INS_GOOD, "dvl_scale_error": 0.002,
                                "dvl_misalignment_deg": 2.0}},
}
