"""Sinew: segmented anatomical surfaces to finite-element tetrahedral models (Blender extension).

The Blender parts are imported when the extension is registered, not when this package is
imported, so ``core`` stays importable (and testable) without Blender.
"""


def register():
    from .addon import register as register_addon
    register_addon()


def unregister():
    from .addon import unregister as unregister_addon
    unregister_addon()
