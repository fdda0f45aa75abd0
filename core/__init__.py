"""Sinew core: the pipeline stages on (vertices, faces) arrays. Never imports bpy."""
