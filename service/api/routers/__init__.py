"""The API's routers: clouds (upload, mesh, sdf, info, delete), one-shot reconstruct, health."""
