"""Mesh clean-up (tiny components, Taubin smoothing) and the test-time rotation ensemble, through
the engine, the CLI and the API."""
import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.cli import main as cli_main
from surfr.errors import InputError
from surfr.cleanup import clean_up, drop_small_components
from surfr.options import CleanupOptions
from tests.api_support import ply_bytes, sphere_cloud
from tests.conftest import chamfer_distance


def noisy_sphere_with_bubble(seed: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    big = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    bubble = trimesh.creation.icosphere(subdivisions=1, radius=0.03)
    bubble.apply_translation([0.9, 0.0, 0.0])
    mesh = trimesh.util.concatenate([big, bubble])
    vertices = mesh.vertices + np.random.default_rng(seed).normal(0, 0.01, mesh.vertices.shape)
    return vertices, mesh.faces, len(big.faces)


def test_tiny_components_are_dropped_and_the_shape_kept():
    vertices, faces, big_faces = noisy_sphere_with_bubble()
    kept_vertices, kept_faces, _ = drop_small_components(vertices, faces, 0.01)
    assert len(kept_faces) == big_faces and len(kept_vertices) == kept_faces.max() + 1
    assert np.linalg.norm(kept_vertices, axis=1).max() < 0.6
    np.testing.assert_array_equal(kept_vertices[kept_faces], vertices[faces[:big_faces]])


def test_smoothing_operator_is_trimesh_equal_weight_laplacian():
    """On a closed mesh our lean operator smooths exactly as trimesh's own."""
    vertices, faces, big_faces = noisy_sphere_with_bubble()
    ours, _ = clean_up(vertices, faces, 128, CleanupOptions(min_component_share=0.0,
                                                           taubin_iterations=10))
    theirs = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.smoothing.filter_taubin(theirs, lamb=0.5, nu=0.53, iterations=10)
    np.testing.assert_allclose(ours, theirs.vertices, atol=1e-9)
    assert np.abs(ours - vertices).max() > 1e-3      # it did smooth


def test_taubin_smoothing_removes_noise_without_shrinking():
    vertices, faces, big_faces = noisy_sphere_with_bubble()
    smoothed, kept = clean_up(vertices, faces, 128, CleanupOptions())
    radius = np.linalg.norm(smoothed, axis=1)
    noisy_error = np.abs(np.linalg.norm(vertices[:len(radius)], axis=1) - 0.5).mean()
    assert np.abs(radius - 0.5).mean() < 0.6 * noisy_error
    assert abs(radius.mean() - 0.5) < 0.005          # Taubin does not shrink like Laplace
    assert trimesh.Trimesh(smoothed, kept).is_watertight and len(kept) == big_faces


def test_finer_grids_are_smoothed_over_the_same_distance_up_to_a_cap():
    """Iterations grow with the square of the resolution above ``taubin_resolution`` (the
    smoothed distance with their square root), at most ``max_taubin_factor`` times; coarser
    grids keep the configured count. The defaults run 40 at every resolution."""
    assert [CleanupOptions().taubin_steps(r) for r in (32, 64, 128, 256, 512)] == [40] * 5
    post = CleanupOptions(taubin_iterations=10, max_taubin_factor=4.0)
    assert [post.taubin_steps(r) for r in (32, 64, 128, 256, 512)] == [10, 10, 10, 40, 40]
    assert CleanupOptions.none().taubin_steps(512) == 0
    vertices, faces, _ = noisy_sphere_with_bubble()
    at_128, _ = clean_up(vertices, faces, 128, post)
    at_256, _ = clean_up(vertices, faces, 256, post)
    np.testing.assert_array_equal(at_128, clean_up(vertices, faces, 64, post)[0])
    spread = [np.linalg.norm(v, axis=1).std() for v in (at_128, at_256)]
    assert spread[1] < 0.8 * spread[0]                 # the same noise, smoothed further


def test_no_postprocess_keeps_the_raw_mesh():
    vertices, faces, _ = noisy_sphere_with_bubble()
    raw_vertices, raw_faces = clean_up(vertices, faces, 128, CleanupOptions.none())
    np.testing.assert_array_equal(raw_vertices, vertices)
    np.testing.assert_array_equal(raw_faces, faces)


def test_engine_ensemble_meshes_the_shape(engine, sphere):
    encoding = engine.encode(sphere.points)
    single = engine.mesh(encoding, 64, use_cache=False).to_trimesh()
    ensemble = engine.mesh(encoding, 64, use_cache=False, ensemble=3).to_trimesh()
    again = engine.mesh(encoding, 64, use_cache=False, ensemble=3)
    assert ensemble.is_watertight and len(ensemble.faces) > 1000
    assert chamfer_distance(ensemble, sphere.mesh) < 0.03
    np.testing.assert_array_equal(again.faces, ensemble.faces)   # fixed rotations: repeatable
    assert not np.array_equal(single.vertices.shape, ensemble.vertices.shape) or not np.allclose(
        single.vertices, ensemble.vertices)


def test_ensemble_members_keep_their_values(engine, sphere):
    """A repeat of an ensemble mesh is answered from the cloud's value lattice (no decoder query,
    the same bytes as a mesh without the cache); after it, the single model (the ensemble's
    first member) and a larger ensemble decode only what their members lack."""
    encoding = engine.encode(sphere.points)
    first = engine.mesh(encoding, 48, ensemble=2)
    again = engine.mesh(encoding, 48, ensemble=2)
    assert first.decoder_queries == 2 * first.num_queries > 0 and again.decoder_queries == 0
    np.testing.assert_array_equal(again.vertices, first.vertices)
    np.testing.assert_array_equal(again.faces, first.faces)
    fresh = engine.mesh(engine.encode(sphere.points), 48, ensemble=2, use_cache=False)
    np.testing.assert_array_equal(fresh.vertices, first.vertices)
    single = engine.mesh(encoding, 48)
    assert single.decoder_queries < 0.5 * single.num_queries   # member 0's values reused
    larger = engine.mesh(encoding, 48, ensemble=3)
    assert larger.num_queries <= larger.decoder_queries < 1.5 * larger.num_queries
    assert not np.array_equal(single.vertices.shape, first.vertices.shape) or not np.allclose(
        single.vertices, first.vertices)


def test_ensemble_sdf_is_the_field_of_ensemble_meshes(engine, sphere):
    """``Engine.sdf(..., ensemble=N)`` answers the field an N-ensemble mesh is the zero set of:
    ~0 at the raw mesh's vertices, negative inside, positive outside, and not the single
    model's field."""
    encoding = engine.encode(sphere.points)
    mesh = engine.mesh(encoding, 48, ensemble=2, cleanup=CleanupOptions.none())
    voxel = np.ptp(sphere.points, axis=0).max() / 48
    at_vertices = engine.sdf(encoding, mesh.vertices, ensemble=2)
    assert np.median(np.abs(at_vertices)) < 0.05 * voxel
    assert np.abs(at_vertices - engine.sdf(encoding, mesh.vertices)).max() > 1e-4 * voxel
    centre_and_outside = np.array([[0.0, 0.0, 0.0], [0.45, 0.45, 0.45]])
    inside, outside = engine.sdf(encoding, centre_and_outside, ensemble=2)
    assert inside < 0 < outside
    with pytest.raises(InputError, match="ensemble"):
        engine.sdf(encoding, centre_and_outside, ensemble=9)


@pytest.mark.parametrize("ensemble", [0, 9, 2.5, True])
def test_engine_refuses_a_bad_ensemble(engine, sphere, ensemble):
    encoding = engine.encode(sphere.points[:500])
    with pytest.raises(InputError, match="ensemble"):
        engine.mesh(encoding, 32, ensemble=ensemble)


def test_cli_ensemble_and_raw_options(tmp_path, sphere):
    cloud = tmp_path / "sphere.xyz"
    np.savetxt(cloud, sphere.points[:3000])
    for name, options in (("smooth.ply", []), ("raw.ply", ["--raw"]),
                          ("ensemble.ply", ["--ensemble", "2"])):
        assert cli_main(["reconstruct", str(cloud), "-o", str(tmp_path / name),
                         "--resolution", "48", *options]) == 0
    smooth, raw = (trimesh.load(tmp_path / n, force="mesh") for n in ("smooth.ply", "raw.ply"))
    assert len(smooth.faces) > 500 and len(raw.faces) > 500
    assert smooth.vertices.shape != raw.vertices.shape or not np.allclose(
        np.sort(smooth.vertices, 0), np.sort(raw.vertices, 0))   # pieces dropped, or smoothed
    assert trimesh.load(tmp_path / "ensemble.ply", force="mesh").is_watertight


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(Settings())) as client:
        yield client


def test_api_mesh_options_change_the_mesh_and_its_etag(client):
    body = ply_bytes(sphere_cloud(2000))
    cloud_id = client.post("/v1/clouds", files={"file": ("sphere.ply", body)}).json()["id"]
    answers = {params: client.get(f"/v1/clouds/{cloud_id}/mesh?resolution=40&format=ply{params}")
               for params in ("", "&raw=true", "&ensemble=2")}
    for response in answers.values():
        assert response.status_code == 200, response.text
        assert trimesh.load(trimesh.util.wrap_as_stream(response.content), file_type="ply",
                            force="mesh").is_watertight
    assert len({r.headers["ETag"] for r in answers.values()}) == 3
    assert len({r.content for r in answers.values()}) == 3
    repeat = client.get(f"/v1/clouds/{cloud_id}/mesh?resolution=40&format=ply&ensemble=2")
    assert repeat.headers["X-Decoder-Queries"] == "0"            # the ensemble's values cached
    assert repeat.content == answers["&ensemble=2"].content
    bad = client.get(f"/v1/clouds/{cloud_id}/mesh?resolution=40&ensemble=20")
    assert bad.status_code == 422
