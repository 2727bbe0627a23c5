"""Configuration: pydantic models, one per stage, loaded from YAML with `--set` overrides.

Three parts, each a module: the stages' schema (`stages`), the simulator's schema and its
presets (`simulation`, `presets`), and loading with overrides and dumping (`loading`), on a
shared strict base (`fields`). Every model forbids unknown keys (a typo must fail, not be
ignored). Errors come out as a single `ConfigError` line naming the file, the dotted key and
the problem. The names below are the package's interface.
"""

from bathyslam.config.fields import MAX_WORKERS, StrictModel
from bathyslam.config.loading import (REPLACED, apply_overrides, config_from_dict, config_keys,
                                      dump_config, load_config, suggest_key)
from bathyslam.config.simulation import (FixesConfig, MbesConfig, SensorsConfig,
                                         SimulationConfig, TerrainConfig, TrajectoryConfig)
from bathyslam.config.stages import (BathySlamConfig, ComputeConfig, DatasetConfig, GraphConfig,
                                     MappingConfig, NavigationConfig, OutputConfig, PcssConfig,
                                     PlaceConfig, SubmapConfig, VerificationConfig,
                                     keyframes_per_pass, search_caps)
from bathyslam.errors import ConfigError

__all__ = ["MAX_WORKERS", "REPLACED", "BathySlamConfig", "ComputeConfig", "ConfigError",
           "DatasetConfig", "FixesConfig", "GraphConfig", "MappingConfig", "MbesConfig",
           "NavigationConfig", "OutputConfig", "PcssConfig", "PlaceConfig", "SensorsConfig",
           "SimulationConfig", "StrictModel", "SubmapConfig", "TerrainConfig",
           "TrajectoryConfig", "VerificationConfig", "apply_overrides", "config_from_dict",
           "config_keys", "dump_config", "keyframes_per_pass", "load_config", "search_caps",
           "suggest_key"]
