"""Benchmarks (run as ``python -m benchmarks.<name>``); figures in benchmarks/README.md."""
