"""The typed pipeline configuration (:mod:`.sections`) and its one strict loader
(:mod:`.loader`)."""

from pipeline.config.loader import (
    Layer,
    build_config,
    config_dict,
    load_config,
    load_optics_preset,
    load_pipeline_config,
    parse_set,
    with_overrides,
)
from pipeline.config.sections import PipelineConfig

__all__ = ["Layer", "PipelineConfig", "build_config", "config_dict",
           "load_config", "load_optics_preset", "load_pipeline_config", "parse_set",
           "with_overrides"]
