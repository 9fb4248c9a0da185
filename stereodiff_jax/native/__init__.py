"""C++ sources built on demand (stereodiff_jax/onednn.py builds onednn_conv.cc)."""
