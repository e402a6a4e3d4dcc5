"""The HTTP service: a FastAPI application (routers, schemas and dependencies apart) in front of
the durable job store and the worker pool.

May import: every layer below it (``core``, ``errors``, ``inference``, ``io``, ``jobs``, ``service.run``);
nothing imports it but the command line.
"""
