"""Deprecated: `vacgrasp_jax.grasping.refine` is now `vacgrasp_jax.grasping.refine_network`; the old name
works for one release, with a DeprecationWarning."""

from vacgrasp_jax._deprecation import moved

__getattr__ = moved(__name__, "vacgrasp_jax.grasping.refine_network")
