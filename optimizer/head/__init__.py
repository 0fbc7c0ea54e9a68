"""FLAME-layout head models: files, skinning, UVs, regions, the optimiser's template."""

from .flame_file import FLAME_JOINT_NAMES, HeadArrays, HeadFileError, read_head_file
from .model import HeadModel, load_head_model
from .safe_pickle import UnsafePickleError
from .standin import write_standin_head
from .template import Template, TemplateConfig, prepare_template

__all__ = [
    "FLAME_JOINT_NAMES",
    "HeadArrays",
    "HeadFileError",
    "HeadModel",
    "Template",
    "TemplateConfig",
    "UnsafePickleError",
    "load_head_model",
    "prepare_template",
    "read_head_file",
    "write_standin_head",
]
