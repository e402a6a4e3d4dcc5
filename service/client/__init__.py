"""The batch client: many pairs from a manifest sent to a DeepSim service, resumable."""
