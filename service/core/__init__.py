"""Facts shared by every layer of the service (pipeline, API, jobs, client).

May import: ``service.errors`` only (nothing above it).
"""
