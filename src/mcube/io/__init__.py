"""Loaders and writers at the edges of the pipeline, one module per format."""
