"""DynaWM: Mamba-3 action encoder, V-JEPA 2 video encoder, state encoder and the flow DiT.

transformers (for V-JEPA 2) is imported only when a model with a video encoder is built.
"""

from dynagrasp_data.model.config import DEFAULT_VARIANT, SIZES, VARIANTS, DynaWMConfig, make_config
from dynagrasp_data.model.dynawm import DynaWM, format_parameter_counts, parameter_counts, size_parameter_counts
from dynagrasp_data.model.normalizer import Normalizer

__all__ = [
    "DEFAULT_VARIANT",
    "SIZES",
    "VARIANTS",
    "DynaWM",
    "DynaWMConfig",
    "Normalizer",
    "format_parameter_counts",
    "make_config",
    "parameter_counts",
    "size_parameter_counts",
]
