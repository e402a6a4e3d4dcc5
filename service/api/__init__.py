"""The HTTP service: a FastAPI application (routers, schemas and dependencies apart) in front of
the durable job store and the worker pool."""
