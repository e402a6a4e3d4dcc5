"""One router per resource: health, models, match (synchronous), jobs, metrics, docs."""
