"""The Blender side of Sinew, under the registration in the extension's ``__init__.py``:

- ``adapters/``: Blender meshes and scenes <-> core's arrays (``meshdata``), dataset import
  (``scene_import``), materials (``appearance``), the preview render (``preview``), the FE model
  from the scene's tet meshes (``fe_export``);
- ``pipeline/``: the stage records and their runner (``stages``: :data:`stages.STAGES`), the
  batch run (``batch``) and the command line (``cli``);
- ``properties`` (the scene's parameters and per-object settings) and ``preferences`` (the
  machine's settings).
"""
