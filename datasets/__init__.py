"""Synthetic world, nuScenes-format writer and reader, ground-truth rasters, depth completion."""
