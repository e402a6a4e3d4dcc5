"""The batch client: many pairs from a manifest sent to a DeepSim service, resumable.

May import: ``service.core`` only: it talks to a service over HTTP, never to its code.
"""
