"""The synthetic driving world written in nuScenes format (``superfusion simulate``).

world: roads, markings, objects; map: the map expansion; ground / lidar / camera / depth:
the sensors; rig: sensor poses; tables / annotations / scenes: the nuScenes records;
simulate: the whole dataset. The reader (``datasets.nuscenes``) never imports this package.
"""
