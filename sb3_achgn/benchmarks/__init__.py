"""Benchmarks: programs that print tables and draw plots (``docs/benchmarks.md``); not tests."""
