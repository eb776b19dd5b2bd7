"""The HTTP service: the FastAPI app (``surfr.api.app``) and its parts."""
