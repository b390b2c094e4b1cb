"""Cameras, culling, levels of detail and picking: the numpy twins of cull.comp."""
