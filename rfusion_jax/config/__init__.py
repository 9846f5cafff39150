"""Typed configuration: frozen dataclasses are the schema, YAML holds values.

Values come from, in order: the dataclass defaults (the paper's numbers), a YAML file, and
dotted command-line overrides such as ``world.n_objects=20``; everything is validated at load
time. ``schema`` joins the sections (declared by stage in ``cell_schema``, ``sensing_schema``
and ``learning_schema``), ``load`` reads and checks files and overrides, ``migrate`` rebuilds
the configs stored in older artifacts. No module here imports JAX.
"""

from rfusion_jax.config.load import (
    describe,
    from_dict,
    load_config,
    load_yaml,
    read_yaml_file,
    without_removed_fields,
)
from rfusion_jax.config.migrate import PRE_FIELD_VALUES, config_from_json, with_pre_field_values
from rfusion_jax.config.schema import (
    OBJECT_TYPE_NAMES,
    REMOVED_FIELDS,
    SCHEMA_VERSION,
    CameraConfig,
    Config,
    ConfigError,
    EnvConfig,
    EvalConfig,
    FusionConfig,
    RFConfig,
    ToolConfig,
    TrainConfig,
    TruthConfig,
    WorldConfig,
    to_dict,
)

__all__ = [
    "SCHEMA_VERSION",
    "OBJECT_TYPE_NAMES",
    "PRE_FIELD_VALUES",
    "REMOVED_FIELDS",
    "Config",
    "ConfigError",
    "WorldConfig",
    "ToolConfig",
    "CameraConfig",
    "RFConfig",
    "FusionConfig",
    "EnvConfig",
    "TrainConfig",
    "EvalConfig",
    "TruthConfig",
    "load_config",
    "load_yaml",
    "read_yaml_file",
    "from_dict",
    "to_dict",
    "config_from_json",
    "with_pre_field_values",
    "without_removed_fields",
    "describe",
]
