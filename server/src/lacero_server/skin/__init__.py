"""Skinned, animated models: glTF skin loading, clip sampling, linear blend skinning."""
