"""Benchmarks of the environments and of training, and the soak test."""
