"""NeRF SLAM: tracking against the map, online mapping, tracking health, the LeafSystem."""
