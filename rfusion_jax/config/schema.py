"""The configuration's schema: one frozen dataclass per stage, its defaults the paper's numbers.

Every stage reads one section (``cfg.world``, ``cfg.camera`` ...). The sections live by stage:
``cell_schema`` (world, tool, camera), ``sensing_schema`` (rf, fusion), ``learning_schema``
(env, train, eval) and ``truth_schema`` (the world's true parameters, apart from the
calibration), each field built with ``fields.setting`` (its help text and range, which the
loader, ``config/load.py``, checks values against). Cross-field checks live in each section's
``validate`` method; this module joins the sections into :class:`Config`.

No module of this package imports JAX (the NumPy runtime uses it too).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import yaml

from rfusion_jax.config.cell_schema import OBJECT_TYPE_NAMES, CameraConfig, ToolConfig, WorldConfig
from rfusion_jax.config.fields import ConfigError, setting
from rfusion_jax.config.learning_schema import EnvConfig, EvalConfig, TrainConfig
from rfusion_jax.config.sensing_schema import FusionConfig, RFConfig
from rfusion_jax.config.truth_schema import TruthConfig

SCHEMA_VERSION = 1

# Fields removed from the schema that older files and artifacts may still carry; no code read
# them, so the loader drops them (``load.without_removed_fields``) and such a file loads as before.
REMOVED_FIELDS: dict[str, tuple[str, ...]] = {
    "rf": ("tx_power_dbm",),  # recorded beside the calibration; the link budget is rf.snr_ref_db
}


@dataclass(frozen=True)
class Config:
    """The whole configuration; one section per stage."""

    world: WorldConfig = field(default_factory=WorldConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    rf: RFConfig = field(default_factory=RFConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    truth: TruthConfig = field(default_factory=TruthConfig)  # the world apart from the beliefs
    schema_version: int = setting(SCHEMA_VERSION, "config schema version", 1, None)

    def validate(self) -> None:
        if self.schema_version > SCHEMA_VERSION:
            raise ConfigError(
                f"schema_version={self.schema_version}: this rfusion_jax reads config schema "
                f"versions up to {SCHEMA_VERSION} (the file was written by a newer version)"
            )
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v) and hasattr(v, "validate"):
                v.validate()
        self.truth.check_world(self.rf)  # the world's RF level takes only some truth keys

    def to_dict(self) -> dict:
        return to_dict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def replace(self, **sections: Any) -> Config:
        return dataclasses.replace(self, **sections)


def to_dict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_dict(x) for x in obj]
    return obj


__all__ = [
    "SCHEMA_VERSION",
    "REMOVED_FIELDS",
    "OBJECT_TYPE_NAMES",
    "ConfigError",
    "Config",
    "WorldConfig",
    "ToolConfig",
    "CameraConfig",
    "RFConfig",
    "FusionConfig",
    "EnvConfig",
    "TrainConfig",
    "EvalConfig",
    "TruthConfig",
    "to_dict",
]
