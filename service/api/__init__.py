"""The HTTP service: FastAPI app (``service.api.app``), routers, schemas, errors, metrics, settings."""
