"""Throughput and fidelity benchmarks of pamp's envs and training loop (see benchmarks/README.md)."""
