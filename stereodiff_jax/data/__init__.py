"""Stereo data: file formats (`io`), datasets and pipelines. NumPy only, no JAX."""
