"""Facts shared by every layer of the service (pipeline, API, jobs, client), importing nothing above."""
