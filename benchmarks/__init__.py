"""Evaluations and benchmarks (make eval, make bench); each prints its figures and the peers'."""
