"""Universal Manifold Embedding: local descriptors and the Grassmann distance."""
