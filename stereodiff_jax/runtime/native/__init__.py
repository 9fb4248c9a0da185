"""C++ sources built on demand (stereodiff_jax/runtime/onednn.py builds onednn_conv.cc)."""
