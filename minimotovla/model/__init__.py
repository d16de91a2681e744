"""The network of MotoVLA: a tiny PaliGemma-like VLM and the Predictor.

One paper idea per file, each readable alone:

- ``config.py``    the config dataclasses and presets (``tiny``, ``classroom``, ``paper``)
- ``attention.py`` the attention rule (prefix-LM + predictor blocks), rotary positions,
                   the Gemma-like block, the Mixture-of-Transformers layer, the KV cache
- ``vlm.py``       SigLIP-like vision encoder + Gemma-like decoder (the VLM)
- ``predictor.py`` the Predictor tower and its interchangeable IO sets
- ``motovla.py``   both together: the uncached training pass and the cached sampler
- ``tokenizer.py`` word-level tokenizer with PaliGemma-style ``<locXXXX>`` tokens

    from minimotovla.model import MotoVLA, model_config
    model = MotoVLA(model_config("tiny", vocab_size=64), io=("points",))
"""
from .attention import KVCache, attention_mask, mot_layer, predictor_ar
from .config import (
                     IO_KINDS,
                     MODEL_PRESETS,
                     ModelConfig,
                     PredictorConfig,
                     VisionConfig,
                     VLMConfig,
                     check_towers,
                     model_config,
)
from .motovla import MotoVLA, count_parameters, parameter_table
from .predictor import IOSet, Predictor, io_shapes
from .tokenizer import Tokenizer
from .vlm import VLM, VisionEncoder, images_from_uint8, preprocess_image

__all__ = ["KVCache", "attention_mask", "mot_layer", "predictor_ar", "IO_KINDS", "MODEL_PRESETS",
           "ModelConfig", "PredictorConfig", "VisionConfig", "VLMConfig", "check_towers", "model_config",
           "MotoVLA", "count_parameters", "parameter_table", "IOSet", "Predictor", "io_shapes", "Tokenizer",
           "VLM", "VisionEncoder", "images_from_uint8", "preprocess_image"]
