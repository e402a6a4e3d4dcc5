"""One router per resource: health, models, match (synchronous), jobs, metrics, docs.

May import: the API's schemas and dependencies and the layers below the API.
"""
