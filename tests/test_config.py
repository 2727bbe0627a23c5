"""Config loading: shipped configs validate; bad keys, types and values fail in one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bathyslam.config import apply_overrides, dump_config, load_config, search_caps
from bathyslam.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


def test_every_shipped_config_loads():
    names = {p.stem for p in CONFIGS}
    assert {"synthetic", "synthetic_shallow", "antarctica"} <= names
    assert len([n for n in names if n.startswith("seaward_")]) == 4
    for path in CONFIGS:
        cfg = load_config(path)
        d = cfg.submaps.crop_half_size_m
        expected = 10.0 if "shallow" in path.stem or "seaward" in path.stem else 100.0
        assert d == (80.0 if path.stem == "synthetic_bag" else expected)


def test_presets_fill_values_and_explicit_values_win():
    cfg = load_config(ROOT / "configs/synthetic.yaml", ["simulation.mbes.n_beams=64"])
    assert cfg.simulation.mbes.n_beams == 64
    assert cfg.simulation.mbes.swath_deg == 120.0
    assert cfg.simulation.trajectory.vehicle == "auv"
    shallow = load_config(ROOT / "configs/synthetic_shallow.yaml")
    assert shallow.simulation.trajectory.vehicle == "surface"
    assert shallow.simulation.mbes.n_beams == 128


def test_sensor_quality_presets_differ():
    good = load_config(ROOT / "configs/synthetic.yaml", ["simulation.sensors.quality=good"])
    poor = load_config(ROOT / "configs/synthetic.yaml", ["simulation.sensors.quality=poor"])
    assert good.simulation.sensors.dvl_scale_error < poor.simulation.sensors.dvl_scale_error
    assert good.simulation.sensors.mag_bias_ut < poor.simulation.sensors.mag_bias_ut


def test_dumped_config_reloads_identically(tmp_path):
    cfg = load_config(ROOT / "configs/synthetic_shallow.yaml")
    path = tmp_path / "dumped.yaml"
    path.write_text(dump_config(cfg))
    assert load_config(path).model_dump() == cfg.model_dump()


def test_auto_caps_follow_d_and_the_spacing_not_the_survey():
    deep = load_config(ROOT / "configs/antarctica.yaml")
    assert (deep.pcss.retrieval_top_k, deep.verification.max_per_query) == ("auto", "auto")
    # 2 sqrt(2) d / spacing = 5.66 -> 6 keyframes a pass; 4 passes scored, 2 registered
    assert search_caps(deep) == (24, 12)
    dense = load_config(ROOT / "configs/antarctica.yaml", ["submaps.keyframe_spacing_m=25"])
    assert search_caps(dense) == (48, 24)
    fixed = load_config(ROOT / "configs/antarctica.yaml", ["pcss.retrieval_top_k=0",
                                                            "verification.max_per_query=5"])
    assert search_caps(fixed) == (0, 5)
    resolved = deep.resolved()
    assert (resolved.pcss.retrieval_top_k, resolved.verification.max_per_query) == (24, 12)
    assert resolved.name == deep.name
    assert dump_config(deep).rstrip().endswith(
        "pcss.retrieval_top_k auto = 24, verification.max_per_query auto = 12 (0: no cap)")


@pytest.mark.parametrize("override, fragment", [
    ("simulation.mbes.n_beamz=3",
     "simulation.mbes.n_beamz: unknown key (did you mean simulation.mbes.n_beams?)"),
    ("pcss.score_treshold=3",
     "pcss.score_treshold: unknown key (did you mean pcss.score_threshold?)"),
    ("submaps.score_threshold=3", "unknown key (did you mean pcss.score_threshold?)"),
    ("simulation.mbes.n_beams=many", "simulation.mbes.n_beams: Input should be a valid integer"),
    ("simulation.mbes.n_beams=-3", "simulation.mbes.n_beams: Input should be greater than"),
    ("simulation.preset=abyss", "simulation.preset"),
    ("dataset.format=s7k", "dataset.format"),
    ("submaps.crop_half_size_m=0", "submaps.crop_half_size_m"),
    ("nosection.key=1", "nosection: unknown key"),
    ("pcss.retrieval_top_k=-2", "pcss.retrieval_top_k: Value error, expected auto or a whole"),
    ("verification.max_per_query=many", "verification.max_per_query: Value error, expected auto"),
])
def test_bad_values_name_file_and_key(override, fragment):
    with pytest.raises(ConfigError) as err:
        load_config(ROOT / "configs/synthetic.yaml", [override])
    msg = str(err.value)
    assert msg.startswith(str(ROOT / "configs/synthetic.yaml"))
    assert fragment in msg
    assert "\n" not in msg


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("seed: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML at line"):
        load_config(bad)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(scalar)


def test_override_parsing():
    data = apply_overrides({"a": {"b": 1}}, ["a.b=2.5", "a.c=[1, 2]", "d.e=text"])
    assert data == {"a": {"b": 2.5, "c": [1, 2]}, "d": {"e": "text"}}
    with pytest.raises(ConfigError, match="expected section.key=value"):
        apply_overrides({}, ["novalue"])
    with pytest.raises(ConfigError, match="is not a section"):
        apply_overrides({"a": 1}, ["a.b=2"])


def test_cli_reports_config_errors_in_one_line_with_exit_2():
    proc = subprocess.run(
        [sys.executable, "-m", "bathyslam", "run", str(ROOT / "configs/synthetic.yaml"),
         "--set", "simulation.trajectory.speed_mps=fast"],
        capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "simulation.trajectory.speed_mps" in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("config", sorted(p.name for p in (ROOT / "configs").glob("*.yaml")))
def test_dump_config_loads_back_for_every_shipped_config(tmp_path, config):
    """`dump-config c.yaml > d.yaml; run d.yaml`: the dump is YAML as it is, never wrapped at
    the terminal's width (long paths and comments once split over lines and did not load)."""
    from typer.testing import CliRunner

    from bathyslam.cli import app

    sets = [] if config == "synthetic_shallow.yaml" else ["--set", "mapping.grid_cell_m=1"]
    out = CliRunner().invoke(app, ["dump-config", str(ROOT / "configs" / config), *sets])
    assert out.exit_code == 0, out.output
    dumped = tmp_path / "d.yaml"
    dumped.write_text(out.stdout)
    back, shipped = load_config(dumped).model_dump(), load_config(ROOT / "configs" / config,
                                                                  sets[1:]).model_dump()
    if not sets:  # the survey was simulated for the cell in effect: NOAA's 1 m at 10 m depth
        assert back["mapping"]["grid_cell_m"] == 1.0
        back["mapping"]["grid_cell_m"] = "auto"
    assert back == shipped
