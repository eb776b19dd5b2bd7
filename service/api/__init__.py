"""The HTTP service: the FastAPI app (``service.api.app``) and its parts."""
