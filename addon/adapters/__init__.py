"""Blender adapters: scene meshes <-> core arrays, dataset import, materials, the preview
render, the FE model from the scene."""
