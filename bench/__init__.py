"""Benchmarks and long runs (``python bench/NAME.py``); a package so that their shared harness
(:mod:`bench.virtual_link`) can be imported by the scripts and the tests alike."""
