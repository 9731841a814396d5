"""Backends of the hot path: the native C++ kernels (``native``) beside the Python reference implementation."""
