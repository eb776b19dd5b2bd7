"""Clouds meshed in tiles: the plan follows the point spacing, every voxel takes its value from the
tile whose core holds it so the pieces join into one seamless mesh, a region gives the whole
mesh's faces there, open surfaces are trimmed where no point is, and objects that fit one cube
are not tiled. The machinery is checked with exact signed distances standing in for the
decoder (``exact_decoder``), so these tests judge the tiling, not the network."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import chamfer_distance, sample_cloud, sphere_mesh, torus_mesh
from scipy.spatial import cKDTree

from surfr import CleanupOptions, Engine, MeshOptions
from surfr.options import DEFAULT_TILES
from surfr.scene.plan import plan_tiles, sliver_tiles
from surfr.scene.tiles import TiledEncoding, encoding_from_bytes

MAJOR, MINOR = 0.35, 0.15  # conftest's torus
CLOSED = MeshOptions(surface="closed")
SMALL_TILES = DEFAULT_TILES.replace(tile_above_points=1000, target_model_spacing=0.09)
"""Tiles about a third of the torus wide (the plan's rule, with a coarser target spacing)."""


def torus_sdf(x: np.ndarray) -> np.ndarray:
    return np.hypot(np.hypot(x[:, 0], x[:, 1]) - MAJOR, x[:, 2]) - MINOR


def ground_sdf(x: np.ndarray) -> np.ndarray:
    """A ground slab from z = -0.5 to 0 (its top scanned, its bottom not) with a 0.4 m box
    standing on it at the origin."""
    box = np.max(np.abs(x - [0.0, 0.0, 0.2]) - 0.2, axis=1)
    return np.minimum(np.abs(x[:, 2] + 0.25) - 0.25, box)


def exact_decoder(engine: Engine, sdf) -> None:
    """The engine decodes ``sdf`` (input frame) exactly, in each encoding's model units."""
    def model_sdf(encoding, queries, timer, knn):
        norm = encoding.normalisation
        return (sdf(norm.to_input(queries)) * norm.scale).astype(np.float32)
    engine.model_sdf = model_sdf


@pytest.fixture(scope="module")
def exact_torus():
    engine = Engine(threads=2, tiles=SMALL_TILES)
    exact_decoder(engine, torus_sdf)
    return engine, engine.encode(sample_cloud(torus_mesh(), 8000, seed=2))


def test_objects_that_fit_one_cube_are_not_tiled(engine):
    assert plan_tiles(sample_cloud(sphere_mesh(), 6000, seed=1), DEFAULT_TILES) is None
    assert not isinstance(engine.encode(sample_cloud(sphere_mesh(), 6000, seed=1)),
                          TiledEncoding)


def test_the_plan_follows_the_point_spacing():
    """A 20 m ground of 100k points is tiled; the tile span puts its spacing where the training
    clouds' is, and every point lies in exactly one planned core."""
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(0, 20, (100_000, 2)), rng.normal(0, 0.003, 100_000)])
    plan = plan_tiles(ground, DEFAULT_TILES)
    assert plan is not None and len(plan.tiles) > 4
    assert plan.span_side == pytest.approx(plan.spacing * 1.8 / DEFAULT_TILES.target_model_spacing)
    cores = np.floor((ground - plan.origin) / plan.core_side).astype(int)
    assert {tuple(c) for c in np.unique(cores, axis=0)} == set(plan.tiles)


def test_the_grid_shift_moves_the_tile_grid_and_keeps_every_point_in_a_core():
    """``grid_shift`` moves the origin back by its shares of a core (the benchmark's way to put
    surfaces elsewhere in their tiles); the ground then lies half a core up in its tiles."""
    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(0, 20, (100_000, 2)), rng.normal(0, 0.003, 100_000)])
    plan = plan_tiles(ground, DEFAULT_TILES)
    shifted = plan_tiles(ground, DEFAULT_TILES.replace(grid_shift=(0.25, 0.0, 0.5)))
    assert shifted.core_side == plan.core_side
    assert shifted.origin == pytest.approx(plan.origin - [0.25 * plan.core_side, 0.0,
                                                          0.5 * plan.core_side])
    cores = np.floor((ground - shifted.origin) / shifted.core_side).astype(int)
    assert {tuple(c) for c in np.unique(cores, axis=0)} == set(shifted.tiles)
    height = (ground[:, 2] - shifted.origin[2]) / shifted.core_side
    assert np.median(height) == pytest.approx(0.5, abs=0.01)  # half a core up in its tiles
    with pytest.raises(ValueError, match="grid_shift"):
        DEFAULT_TILES.replace(grid_shift=(0.0, 0.0, 1.5))


def test_tiles_are_sized_for_the_sparser_part_of_a_scan():
    """A ground scanned from one station, its density falling with range: the tiles are sized
    for the spacing at ``spacing_quantile`` (bigger tiles for a higher quantile, in proportion
    to that spacing), while whether to tile at all follows the median (an object stays one
    cube at any quantile); a voxel size gives the resolution whose voxel is nearest it."""
    rng = np.random.default_rng(4)
    radius = 20 * rng.uniform(0, 1, 150_000)   # uniform in range: denser near the station
    angle = rng.uniform(0, 2 * np.pi, len(radius))
    ground = np.column_stack([radius * np.cos(angle), radius * np.sin(angle),
                              rng.normal(0, 0.003, len(radius))])
    median = plan_tiles(ground, DEFAULT_TILES.replace(spacing_quantile=0.5))
    sparse = plan_tiles(ground, DEFAULT_TILES.replace(spacing_quantile=0.8))
    assert sparse.spacing > 1.2 * median.spacing
    assert sparse.span_side / median.span_side == pytest.approx(sparse.spacing / median.spacing)
    assert len(sparse.tiles) < len(median.tiles)
    sphere = sample_cloud(sphere_mesh(), 6000, seed=1)
    assert plan_tiles(sphere, DEFAULT_TILES.replace(spacing_quantile=0.95)) is None
    for voxel in (0.02, 0.05, 0.3):
        resolution = sparse.resolution_for_voxel(voxel)
        assert resolution % 8 == 0
        assert abs(sparse.voxel(resolution) - voxel) <= abs(sparse.voxel(resolution + 8) - voxel)
        assert abs(sparse.voxel(resolution) - voxel) <= abs(sparse.voxel(max(resolution - 8, 8))
                                                            - voxel)
    with pytest.raises(ValueError, match="positive"):
        sparse.resolution_for_voxel(0.0)
    with pytest.raises(ValueError, match="spacing_quantile"):
        DEFAULT_TILES.replace(spacing_quantile=1.0)


def test_a_sliver_of_points_past_a_cores_edge_is_not_meshed():
    """Cores of side 1: (0, 0, 0) holds points deep inside; (1, 0, 0) and (0, 1, 0) only points
    within 0.005 of the face they share with it (a wall's noise past its tile's edge): slivers.
    Not slivers: such a sliver with no deep core across its face, one near two faces, and one
    that also holds a point deeper in."""
    rng = np.random.default_rng(0)
    def near(centre, axis, at, count=200):
        cloud = rng.uniform(-0.3, 0.3, (count, 3)) + centre
        cloud[:, axis] = at + rng.uniform(0, 0.004, count)
        return cloud
    points = np.vstack([
        rng.uniform(0.2, 0.8, (500, 3)),                     # (0, 0, 0): deep
        near([1.5, 0.5, 0.5], 0, 1.0),                       # (1, 0, 0): a sliver at x = 1
        near([0.5, 1.5, 0.5], 1, 1.0),                       # (0, 1, 0): a sliver at y = 1
        near([5.5, 5.5, 5.5], 0, 5.0),                       # (5, 5, 5): nothing deep across
        near([0.5, 0.5, 2.5], 2, 2.0), near([0.5, 0.5, 2.5], 2, 2.996),  # (0, 0, 2): two faces
        near([1.5, 0.5, 1.5], 0, 1.0), [[1.5, 0.5, 1.5]],   # (1, 0, 1): one deep point
        rng.uniform(0.2, 0.8, (50, 3)) + [0, 0, 1]])         # (0, 0, 1): deep
    assert sliver_tiles(points, np.zeros(3), 1.0, 0.005) == {(1, 0, 0), (0, 1, 0)}
    assert sliver_tiles(points, np.zeros(3), 1.0, 0.0) == set()


def test_a_plan_leaves_its_slivers_out_and_reports_them():
    """A few points just past the edge of the torus's outermost cores (a wall's noise) make
    cores of their own: the plan leaves them out, says so, and a stored encoding keeps it."""
    torus = sample_cloud(torus_mesh(), 8000, seed=2)
    before = plan_tiles(torus, SMALL_TILES)
    rim = torus[np.argmax(torus[:, 0])]
    edge = before.origin[0] + (np.floor((rim[0] - before.origin[0]) / before.core_side)
                               + 1) * before.core_side
    rng = np.random.default_rng(1)
    noise = np.column_stack([edge + rng.uniform(0, 0.001, 40) * before.core_side,
                             rim[1] + rng.uniform(-0.02, 0.02, 40),
                             rim[2] + rng.uniform(-0.02, 0.02, 40)])
    cloud = np.vstack([torus, noise])
    plan = plan_tiles(cloud, SMALL_TILES)
    beyond = {tuple(int(i) for i in row)
              for row in np.floor((noise - plan.origin) / plan.core_side).astype(int)}
    assert beyond and beyond <= set(plan.slivers) and not beyond & set(plan.tiles)
    assert plan.tiles == before.tiles and plan.describe()["slivers"] == len(plan.slivers)
    stored = Engine(threads=2, tiles=SMALL_TILES).encode(cloud)
    assert encoding_from_bytes(stored.to_bytes()).plan.slivers == stored.plan.slivers


def test_a_wall_at_a_cores_edge_keeps_its_own_tiles_values():
    """A wall one voxel before the edge of its cores: the tiles past the edge hold no points of
    their own, are refined because the wall's thin solid runs into them, and answer wrongly
    there (outside on both sides, as a tile that sees the wall in its margin from behind did).
    Each voxel past the edge that a wall tile's grid holds takes the wall tile's value, so the
    wall stays; with every voxel taken from its core's tile it is lost."""
    from surfr.errors import NoSurfaceError
    from surfr.scene import pieces
    from surfr.scene.plan import tile_resolution

    def cloud(wall_y):  # grids of one pitch: the spacing, so the plan, is the same for any wall_y
        x, y = np.meshgrid(np.arange(0, 3, 0.02), np.arange(-2, -0.5, 0.02), indexing="ij")
        floor = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
        x, z = np.meshgrid(np.arange(0, 3, 0.02), np.arange(0, 1.5, 0.02), indexing="ij")
        wall = np.column_stack([x.ravel(), np.full(x.size, wall_y), z.ravel()])
        return np.vstack([floor, wall])
    plan = plan_tiles(cloud(0.0), SMALL_TILES)
    resolution = tile_resolution(64)
    voxel = plan.voxel(resolution)
    edge = plan.origin[1] + np.ceil((0.0 - plan.origin[1]) / plan.core_side) * plan.core_side
    wall_y = edge - 0.5 * voxel  # between the core's last voxel and the first one past it
    points = cloud(wall_y)
    engine = Engine(threads=2, tiles=SMALL_TILES)

    def model_sdf(encoding, queries, timer, knn):
        norm = encoding.normalisation
        y = norm.to_input(queries)[:, 1]
        if norm.centre[1] < edge:   # a wall tile: a thin solid just behind the wall
            sdf = np.abs(y - (wall_y + 0.75 * voxel)) - 0.75 * voxel
        else:                       # past the edge: outside on both sides of the wall
            sdf = np.abs(y - wall_y) + 0.5 * voxel
        return (sdf * norm.scale).astype(np.float32)
    engine.model_sdf = model_sdf
    encoding = engine.encode(points)
    assert plan_tiles(points, SMALL_TILES).core_side == plan.core_side

    def wall_faces(mesh):
        centres = mesh.to_trimesh().triangles_center
        return int(np.sum((np.abs(centres[:, 1] - wall_y) < 0.5 * voxel)
                          & (centres[:, 0] > 0.2) & (centres[:, 0] < 2.8)
                          & (centres[:, 2] > 0.2) & (centres[:, 2] < 1.3)))
    kept = wall_faces(engine.mesh(encoding, 64, meshing=CLOSED, use_cache=False))
    assert kept > 2 * (2.6 / voxel) * (1.1 / voxel) * 0.9  # two triangles a voxel, nearly all
    original = pieces.take_owners_values
    try:
        pieces.take_owners_values = lambda levels, tile, cores, planned=frozenset(): original(
            levels, tile, cores)
        try:
            lost = wall_faces(engine.mesh(encoding, 64, meshing=CLOSED, use_cache=False))
        except NoSurfaceError:  # the wall was the only surface
            lost = 0
    finally:
        pieces.take_owners_values = original
    assert lost < 0.1 * kept


def test_a_torus_three_tiles_wide_comes_back_closed_with_genus_one(exact_torus):
    engine, encoding = exact_torus
    assert isinstance(encoding, TiledEncoding)
    assert encoding.plan.describe()["grid"][0] >= 3
    mesh = engine.mesh(encoding, 64, meshing=CLOSED)
    result = mesh.to_trimesh()
    assert result.is_watertight and result.euler_number == 0  # genus 1, no seam left open
    assert len(result.split(only_watertight=False)) == 1
    assert np.abs(torus_sdf(mesh.vertices)).max() < 0.5 * encoding.plan.voxel(64)
    assert chamfer_distance(result, torus_mesh()) < 0.012
    assert mesh.tiles["tiles"] == len(encoding.plan.tiles)
    assert mesh.tiles["network"] == engine.tile_network


def test_no_faces_doubled_at_the_seams(exact_torus):
    engine, encoding = exact_torus
    mesh = engine.mesh(encoding, 64, meshing=CLOSED)
    faces = np.sort(mesh.faces, axis=1)
    assert len(np.unique(faces, axis=0)) == len(faces)
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    assert len(np.unique(np.round(centroids, 9), axis=0)) == len(faces)


def test_a_region_across_a_tile_border_gives_the_whole_mesh_faces_there(exact_torus):
    engine, encoding = exact_torus
    plan = encoding.plan
    border = plan.origin[0] + plan.core_side * (1 + min(t[0] for t in plan.tiles))
    region = (border - 0.1, -0.5, -0.5, border + 0.1, 0.5, 0.5)
    raw = CleanupOptions.none()  # smoothing moves vertices by what lies around them
    whole = engine.mesh(encoding, 64, meshing=CLOSED, cleanup=raw)
    part = engine.mesh(encoding, 64, region=region, meshing=CLOSED, cleanup=raw)

    def centroids_in(mesh):
        c = mesh.vertices[mesh.faces].mean(axis=1)
        inside = np.all((c >= region[:3]) & (c <= region[3:]), axis=1)
        return np.sort(np.round(c[inside], 6), axis=0)

    expected = centroids_in(whole)
    assert len(expected) > 500
    np.testing.assert_allclose(centroids_in(part), expected, atol=1e-6)


def test_a_tiled_encoding_survives_bytes(exact_torus):
    engine, encoding = exact_torus
    back = encoding_from_bytes(encoding.to_bytes())
    assert isinstance(back, TiledEncoding) and back.plan.tiles == encoding.plan.tiles
    np.testing.assert_array_equal(back.local_points, encoding.local_points)
    first = engine.mesh(encoding, 48, meshing=CLOSED)
    again = engine.mesh(back, 48, meshing=CLOSED)
    np.testing.assert_array_equal(again.faces, first.faces)


def scanned_ground(points: int = 90_000, seed: int = 3) -> np.ndarray:
    """A 6 × 6 m flat ground with a box on it, sampled densely from above (2 mm noise)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3, 3, (points, 2))
    z = np.where(np.all(np.abs(xy) <= 0.2, axis=1), 0.4, 0.0) + rng.normal(0, 0.002, points)
    sides = rng.uniform(-0.2, 0.2, (points // 20, 2))
    wall = np.column_stack([np.full(len(sides), 0.2), sides[:, 0], sides[:, 1] + 0.2])
    return np.vstack([np.column_stack([xy, z]), wall])


@pytest.fixture(scope="module")
def exact_ground():
    engine = Engine(threads=2)
    exact_decoder(engine, ground_sdf)
    return engine, engine.encode(scanned_ground())


def test_an_open_ground_comes_back_as_one_sheet_without_holes(exact_ground):
    """Closed, the ground's surface runs on past the scan (where the inside under the ground
    meets the outside above it); open, what lies farther than a few spacings from every point is
    trimmed, and under the dense points the sheet has no hole: every point has a face within a
    few spacings."""
    engine, encoding = exact_ground
    assert isinstance(encoding, TiledEncoding)
    closed = engine.mesh(encoding, 64, meshing=CLOSED)
    opened = engine.mesh(encoding, 64)  # auto: open for a tiled cloud
    reach = 3.0 + MeshOptions().trim_spacings * 3 * encoding.plan.spacing
    assert np.abs(closed.vertices[:, :2]).max() > reach + 0.1  # a skirt beyond the scan
    assert np.abs(opened.vertices[:, :2]).max() <= reach
    sheet = opened.to_trimesh()
    # one piece by shared vertices, as the trim counts pieces (a face may hang by a corner)
    assert len(np.unique(trimesh.graph.connected_component_labels(sheet.edges))) == 1
    centroids = sheet.triangles_center
    gap, _ = cKDTree(centroids).query(encoding.input_points()[::7])
    assert gap.max() < 3 * encoding.plan.spacing
    # the surface is where the points are (smoothing rounds the box's edges a little)
    assert np.percentile(np.abs(ground_sdf(opened.vertices)), 99) < 0.5 * encoding.plan.voxel(64)


def test_the_underside_of_a_thin_slab_is_trimmed_as_behind_the_points():
    """A field that closes the scanned ground as a slab 6 cm thick (as a scene-trained network
    tends to): its underside lies within the trim's reach of the points, but behind them, so an
    open mesh has the top alone; without that rule the underside stays."""
    def thin_slab(x):
        box = np.max(np.abs(x - [0.0, 0.0, 0.2]) - 0.2, axis=1)
        return np.minimum(np.abs(x[:, 2] + 0.03) - 0.03, box)

    engine = Engine(threads=2)
    exact_decoder(engine, thin_slab)
    encoding = engine.encode(scanned_ground())
    no_rule = MeshOptions(trim_spacings=10.0, trim_voxels=10.0, trim_behind_voxels=np.inf)
    kept = engine.mesh(encoding, 128, meshing=no_rule)
    def under_the_scan(mesh):  # vertices under the scanned area, not the skirt past its edge
        return mesh.vertices[np.all(np.abs(mesh.vertices[:, :2]) < 2.9, axis=1)]

    assert np.mean(under_the_scan(kept)[:, 2] < -0.045) > 0.3  # the underside, 6 cm down
    opened = engine.mesh(encoding, 128, meshing=no_rule.replace(trim_behind_voxels=0.5))
    assert np.mean(under_the_scan(opened)[:, 2] < -0.045) < 0.01
    gap, _ = cKDTree(opened.to_trimesh().triangles_center).query(
        encoding.input_points()[::7])
    assert gap.max() < 3 * encoding.plan.spacing  # the top has no holes


def test_a_second_sheet_under_the_ground_is_trimmed_as_hidden():
    """A ground scanned sparsely (points 10 voxels apart) and, 5 voxels under it, a second sheet
    facing up towards the points (what a scene-trained network leaves under sparse ground): a
    trim that reaches that far keeps both unless the lower one is hidden behind the sheet that
    explains the points; the ground between its sparse points stays."""
    from surfr.mesh.trim import trim_far_faces

    voxel = 0.02
    def sheet(z):  # a 4 × 4 m grid of triangles a voxel wide, facing up
        n = 200
        x, y = np.meshgrid(np.linspace(-2, 2, n), np.linspace(-2, 2, n), indexing="ij")
        vertices = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])
        i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
        a, b, c, d = i.ravel(), i.ravel() + n, i.ravel() + n + 1, i.ravel() + 1
        return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    top, top_faces = sheet(0.0)
    low, low_faces = sheet(-5 * voxel)
    vertices = np.vstack([top, low])
    faces = np.vstack([top_faces, low_faces + len(top)])
    g = np.arange(-1.9, 1.9, 10 * voxel)
    points = np.column_stack([np.repeat(g, len(g)), np.tile(g, len(g)), np.zeros(len(g) ** 2)])
    reach = MeshOptions(trim_spacings=20.0, trim_voxels=20.0)
    kept = trim_far_faces(vertices, faces, points, voxel, reach.replace(trim_hidden_voxels=np.inf))
    assert np.all(kept >= len(top), axis=1).sum() > 0.9 * len(low_faces)  # the lower sheet stays
    trimmed = trim_far_faces(vertices, faces, points, voxel, reach)
    centres = vertices[trimmed].mean(axis=1)
    assert np.all(centres[:, 2] > -voxel)                        # the lower sheet is gone
    inner = np.all(np.abs(vertices[top_faces].mean(axis=1)[:, :2]) < 1.8, axis=1)
    assert np.sum(centres[:, 2] > -voxel) >= inner.sum()         # the ground between points stays


def test_surface_closed_keeps_objects_watertight(engine, sphere):
    closed = engine.mesh(engine.encode(sphere.points), 48)
    opened = engine.mesh(engine.encode(sphere.points), 48, meshing=MeshOptions(surface="open"))
    assert closed.to_trimesh().is_watertight
    assert len(opened.faces) > 0.9 * len(closed.faces)  # a well-scanned object loses little


def test_signed_distances_of_a_tiled_cloud(exact_torus):
    """Each query is answered by the tile whose core holds it; far from every tile, a positive
    lower bound."""
    engine, encoding = exact_torus
    rng = np.random.default_rng(4)
    near = sample_cloud(torus_mesh(), 500, seed=5) + rng.normal(0, 0.01, (500, 3))
    np.testing.assert_allclose(engine.sdf(encoding, near), torus_sdf(near), atol=1e-5)
    far = np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 3.0]])
    bound = engine.sdf(encoding, far)
    assert np.all(bound > 0) and np.all(bound <= torus_sdf(far))


def test_the_service_reports_and_meshes_a_tiled_cloud():
    """Upload a scene over HTTP: the answer names its tiles, a mesh comes back (open), and the
    signed distances are the tiles'."""
    from fastapi.testclient import TestClient

    from api_support import npy_bytes
    from surfr.api.app import create_app
    from surfr.api.settings import Settings
    from surfr.io.formats import read_cloud

    cloud = scanned_ground(70_000)
    with TestClient(create_app(Settings(threads=2))) as client:
        created = client.post("/v1/clouds?format=npy", content=npy_bytes(cloud))
        assert created.status_code == 201, created.text
        body = created.json()
        assert body["tiles"]["tiles"] > 4 and body["tiles"]["span_side"] > 0
        assert client.get(f"/v1/clouds/{body['id']}").json()["tiles"] == body["tiles"]
        mesh = client.get(f"/v1/clouds/{body['id']}/mesh",
                          params={"resolution": 48, "format": "ply"})
        assert mesh.status_code == 200, mesh.text
        vertices = np.asarray(trimesh.load(trimesh.util.wrap_as_stream(mesh.content),
                                           file_type="ply", process=False).vertices)
        assert len(vertices) > 1000
        assert np.all(vertices.min(axis=0) > cloud.min(axis=0) - 1.0)
        closed = client.get(f"/v1/clouds/{body['id']}/mesh",
                            params={"resolution": 48, "format": "ply", "surface": "closed"})
        assert closed.status_code == 200 and closed.headers["etag"] != mesh.headers["etag"]
        sdf = client.post(f"/v1/clouds/{body['id']}/sdf", json={"points": [[0.0, 2.0, 5.0]]})
        assert sdf.status_code == 200 and sdf.json()["sdf"][0] > 0
    assert len(read_cloud(npy_bytes(cloud), "npy")) == len(cloud)


def test_a_tiled_encoding_round_trips_through_redis(exact_torus):
    from api_support import RedisServer
    from surfr.cache import MemoryCache, RedisCache

    engine, encoding = exact_torus
    engine.mesh(encoding, 48, meshing=CLOSED)  # some decoded values to store
    server = RedisServer().start()
    try:
        cache = RedisCache(server.url, "test", 60, MemoryCache(2 ** 30))
        cache.put("a" * 64, encoding)
        cache.put_values("a" * 64, encoding)
        back = RedisCache(server.url, "test", 60, MemoryCache(2 ** 30)).get("a" * 64)
        assert isinstance(back, TiledEncoding) and back.plan.tiles == encoding.plan.tiles
        assert set(back.values) == set(encoding.values) and back.values.nbytes > 0
        again = engine.mesh(back, 48, meshing=CLOSED)
        assert again.decoder_queries == 0  # every value came back from Redis
    finally:
        server.stop()


def test_the_command_reports_the_tiles(tmp_path, caplog):
    import logging

    from surfr.cli import main

    source, target = tmp_path / "ground.npy", tmp_path / "ground.ply"
    np.save(source, scanned_ground(70_000))
    with caplog.at_level(logging.INFO, logger="surfr.cli"):
        assert main(["reconstruct", str(source), "-o", str(target), "--resolution", "48",
                     "--threads", "2", "--verbose"]) == 0
    reported = [r.getMessage() for r in caplog.records if r.getMessage().startswith("tiles: ")]
    assert reported and '"tiles":' in reported[0] and '"voxel":' in reported[0]
    assert '"network":' in reported[0]  # which of the model's networks ran the tiles
    assert len(trimesh.load(target, process=False).faces) > 1000
