"""Benchmarks: functions returning JSON-ready results; `gpc bench ...` prints them."""
