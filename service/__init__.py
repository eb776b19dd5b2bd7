"""SurfR: watertight meshes from raw, unoriented point clouds, on CPUs (onnxruntime).

``surfr.reconstruct(points, resolution=128)`` meshes one cloud; ``surfr.Engine`` encodes a cloud
once and meshes it many times (``Engine.encode``, ``Engine.mesh``, ``Engine.sdf``). Settings are
frozen option objects: ``PrepareOptions``, ``MeshOptions``, ``CleanupOptions``, and
``TileOptions`` for clouds reconstructed in tiles (scenes).
"""
from surfr.errors import InputError, NoSurfaceError
from surfr.mesh.region import Region
from surfr.model.artifacts import ModelIntegrityError
from surfr.model.encoding import Encoding
from surfr.model.engine import Engine
from surfr.options import CleanupOptions, MeshOptions, PrepareOptions, TileOptions
from surfr.pipeline import reconstruct, resolution_for_voxel
from surfr.result import Mesh
from surfr.scene.tiles import TiledEncoding

__all__ = ["reconstruct", "resolution_for_voxel", "Engine", "Encoding", "TiledEncoding", "Mesh", "Region",
           "PrepareOptions", "MeshOptions", "CleanupOptions", "TileOptions", "InputError",
           "NoSurfaceError", "ModelIntegrityError"]
