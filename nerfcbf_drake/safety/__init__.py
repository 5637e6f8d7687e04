"""The safety filter: barriers on depth images, the candidate search, the visual CBF and its
LeafSystem."""
