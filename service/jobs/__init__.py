"""Durable matching jobs, below the HTTP API.

- ``backend``: the interface the routes use, and the factory choosing a backend from settings
- ``local``: SQLite store (``store``) and a pool of spawned worker processes (``pool``, ``worker``)
  speaking the typed messages of ``protocol``
- ``celery_backend``, ``celery_app``: Redis store (``redis_store``) and Celery workers
- ``errors``: ``QueueFull`` and ``TaskFailed`` (its kind: ``service.core.failures.FailureKind``)

May import: ``core``, ``errors``, ``inference``, ``io``, ``pipeline`` and ``service.run``; never the API.
"""
