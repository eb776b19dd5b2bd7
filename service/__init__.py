"""SurfR runtime: torch-free feature assembly, ONNX engine, meshing, formats, cache and API."""
