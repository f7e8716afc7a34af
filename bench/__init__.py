"""Benchmarks (bench-only dependencies such as Stable-Baselines3 live here, never in shared/)."""
