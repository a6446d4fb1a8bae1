"""One module per resource, each with its ``router``; ``api.app`` includes them all."""
