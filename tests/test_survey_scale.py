"""Survey-sized clouds in bounded work: a tile gathers its points from the cores around it (the
same points as a search of the whole cloud), a survey denser than its surfaces need is planned
with at most ``max_tiles`` tiles whose points are thinned to the planned spacing, a tiled mesh is
coloured piece by piece (as a search of the whole cloud colours it, strays left out), and an
encoding too big for Redis is not cached."""
from __future__ import annotations

import numpy as np
import pytest
from test_tiles import exact_decoder, ground_sdf, scanned_ground

from surfr import Engine
from surfr.colour import vertex_colours
from surfr.options import DEFAULT_TILES, CleanupOptions
from surfr.prepare.checks import principal_spread
from surfr.scene.plan import plan_tiles
from surfr.scene.tiles import TiledEncoding, encoding_from_bytes


@pytest.fixture(scope="module")
def ground_with_strays():
    """The scanned ground, coloured red east of x = 0 and blue west, with 50 green strays
    floating 30 m up (left out as outliers)."""
    rng = np.random.default_rng(8)
    points = scanned_ground(90_000)
    strays = rng.uniform([-3, -3, 30], [3, 3, 31], (50, 3))
    cloud = np.vstack([points, strays])
    colours = np.where(cloud[:, :1] > 0, [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]).astype(np.float32)
    colours[len(points):] = [0.0, 1.0, 0.0]
    return cloud, colours


@pytest.fixture(scope="module")
def exact_ground_with_strays(ground_with_strays):
    engine = Engine(threads=2)
    exact_decoder(engine, ground_sdf)
    cloud, _ = ground_with_strays
    return engine, engine.encode(cloud)


def test_a_tile_gathers_the_points_a_whole_cloud_search_finds(exact_ground_with_strays):
    _, tiled = exact_ground_with_strays
    assert isinstance(tiled, TiledEncoding) and len(tiled.plan.tiles) >= 16  # 4 × 4 and more
    around = list(tiled.plan.tiles) + [(-5, -5, 0), (1000, 0, 0)]  # and two without points
    for tile in around:
        expected = np.flatnonzero(tiled.plan.span_points(tiled.input_points(), tile))
        np.testing.assert_array_equal(tiled.span_rows(tile), expected)


def test_a_survey_denser_than_it_needs_is_planned_within_max_tiles():
    points = scanned_ground(90_000)
    full = plan_tiles(points, DEFAULT_TILES)
    bounded = plan_tiles(points, DEFAULT_TILES.replace(max_tiles=len(full.tiles) // 4))
    assert full.keep_share == 1.0 and full.tile_spacing is None
    assert len(bounded.tiles) <= len(full.tiles) // 4
    assert 0.05 < bounded.keep_share < 0.4  # a quarter of the tiles: some quarter the points
    assert bounded.describe()["keep_share"] == round(bounded.keep_share, 4)
    engine = Engine(threads=2, tiles=DEFAULT_TILES.replace(max_tiles=len(full.tiles) // 4))
    exact_decoder(engine, ground_sdf)
    tiled = engine.encode(points)
    tile = max(tiled.plan.tiles, key=lambda t: len(tiled.span_rows(t)))
    kept = len(tiled.tile_cloud(tile))
    assert kept == int(np.ceil(len(tiled.span_rows(tile)) * tiled.plan.keep_share))
    back = encoding_from_bytes(tiled.to_bytes())
    assert back.plan.tile_spacing == tiled.plan.tile_spacing
    # the coarser tiles still give the ground and the box where the points are
    mesh = engine.mesh(tiled, 48)
    assert len(mesh.faces) > 1000
    assert np.percentile(np.abs(ground_sdf(mesh.vertices)), 99) < 0.5 * tiled.plan.voxel(48)


def test_a_tiled_mesh_is_coloured_tile_by_tile_as_a_whole_cloud_search_colours_it(
        exact_ground_with_strays, ground_with_strays):
    engine, tiled = exact_ground_with_strays
    cloud, colours = ground_with_strays
    assert tiled.kept is not None and int((~tiled.kept).sum()) == 50  # the strays left out
    back = encoding_from_bytes(tiled.to_bytes())
    np.testing.assert_array_equal(back.kept, tiled.kept)
    plain = engine.mesh(tiled, 48)
    mesh = engine.mesh(back, 48, colours=colours)  # piece by piece: the tiles hold the points
    np.testing.assert_array_equal(mesh.vertices, plain.vertices)  # the same mesh, coloured
    np.testing.assert_array_equal(mesh.faces, plain.faces)
    assert plain.colors is None and "colour" in mesh.timings
    # each vertex is coloured where it was extracted, before the smoothing moved it
    unsmoothed = engine.mesh(tiled, 48, cleanup=CleanupOptions.none()).vertices
    np.testing.assert_array_equal(engine.mesh(tiled, 48, cleanup=CleanupOptions.none(),
                                              colours=colours).colors, mesh.colors)
    whole = vertex_colours(unsmoothed, cloud[tiled.kept], colours[tiled.kept])
    assert np.mean(np.all(mesh.colors == whole, axis=1)) > 0.999
    assert not np.any(np.all(mesh.colors == [0, 255, 0], axis=1))  # no stray's green
    east = mesh.vertices[:, 0] > 0.1
    assert np.all(mesh.colors[east] == [255, 0, 0]) and np.all(mesh.colors[~east & (
        mesh.vertices[:, 0] < -0.1)] == [0, 0, 255])


def test_a_large_cloud_spread_is_summed_in_chunks_as_it_is_at_once():
    rng = np.random.default_rng(2)
    points = rng.normal(size=(1_500_000, 3)) * [5.0, 2.0, 0.5] + [512345.0, 4212345.0, 100.0]
    chunked = principal_spread(points)
    at_once = np.sqrt(np.linalg.eigvalsh(np.cov(
        (points - points.mean(axis=0)) / np.ptp(points, axis=0).max(), rowvar=False)))
    np.testing.assert_allclose(chunked, at_once, rtol=1e-9)


def test_an_encoding_too_big_for_redis_is_not_cached(exact_ground_with_strays,
                                                             monkeypatch):
    from api_support import RedisServer
    import surfr.cache
    from surfr.cache import MemoryCache, RedisCache

    if RedisServer.binary is None:
        pytest.skip("redis-server is not installed (.ci/run installs it)")
    _, tiled = exact_ground_with_strays
    monkeypatch.setattr(surfr.cache, "MAX_REDIS_BLOB_BYTES", tiled.nbytes - 1)
    server = RedisServer().start()
    try:
        cache = RedisCache(server.url, "test", 60, MemoryCache(2 ** 30))
        cache.put("b" * 64, tiled)
        assert not cache._client.keys("*")  # nothing sent to Redis
        assert cache.get("b" * 64) is None  # the job encodes it again from the spool
    finally:
        server.stop()


def test_colours_memory_mapped_from_disk_give_the_same_mesh_colours(exact_ground_with_strays,
                                                                     ground_with_strays,
                                                                     tmp_path):
    from surfr.scene.colours import take_rows

    engine, tiled = exact_ground_with_strays
    _, colours = ground_with_strays
    np.save(tmp_path / "colours.npy", colours)
    mapped = np.load(tmp_path / "colours.npy", mmap_mode="r")
    rows = np.random.default_rng(1).integers(0, len(colours), 5000)
    np.testing.assert_array_equal(take_rows(mapped, rows), colours[rows])
    in_memory = engine.mesh(tiled, 48, colours=colours).colors
    from_disk = engine.mesh(tiled, 48, colours=mapped).colors
    np.testing.assert_array_equal(from_disk, in_memory)