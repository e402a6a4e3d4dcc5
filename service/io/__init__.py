"""Reading inputs (images, masks, datasets) and writing the outputs of a match.

May import: ``service.errors`` and ``service.core``; never the pipeline, jobs or API.
"""
