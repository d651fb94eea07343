"""Helpers shared by several test modules (`from helpers import …`: pytest puts this folder on
the path, as it does for the test modules themselves)."""

from __future__ import annotations

from vacgrasp_jax.learn.models import ModelConfig, model_config


def small_model(**overrides) -> ModelConfig:
    """The `tiny` preset cut to two stages of widths 8 and 16 (blocks 1, 1; strides 1, 2): a
    network that compiles and trains in seconds; `overrides` are further `model_config` keys."""
    return model_config("tiny", widths=(8, 16), blocks=(1, 1), strides=(1, 2), **overrides)
