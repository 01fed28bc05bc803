"""Simulated scenes: planted parts over clutter (detection tests and benchmarks); later, the
multi-camera cell."""
