"""BEV head rasters -> vector map elements; JSON / GeoJSON output."""
