"""Benchmarks (`experiments.bench`), the reproduction study (`study.py`) and the PyTorch twin
(`torch_twin.py`); not installed with tdc_jax. Run from the repository root."""
