"""Durable matching jobs: the SQLite job store, the worker pool and the runner joining them."""
