"""Sinew: segmented anatomical surfaces to finite-element tetrahedral models (Blender extension)."""
from .addon import register, unregister  # noqa: F401
