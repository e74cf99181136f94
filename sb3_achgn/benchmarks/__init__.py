"""Benchmarks: programs that print tables and draw plots (``shared/spec/benchmarks.md``); not tests."""
