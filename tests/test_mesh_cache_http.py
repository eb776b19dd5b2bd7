"""The cache pays off over HTTP: X-Decoder-Queries, decoded values kept beside the encoding
(counted in the byte budget), ETag / If-None-Match 304 / Cache-Control on meshes."""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from api_support import ply_bytes, sphere_cloud
from surfr.api.app import create_app
from surfr.api.settings import Settings

CLOUD = sphere_cloud(800, seed=5)


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(Settings(threads=1))) as client:
        yield client


@pytest.fixture
def cloud_id(client):
    response = client.post("/v1/clouds", files={"file": ("sphere.ply", ply_bytes(CLOUD))})
    assert response.status_code in (200, 201), response.text
    yield response.json()["id"]
    client.delete(f"/v1/clouds/{response.json()['id']}")


def mesh(client, cloud_id, **params):
    return client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 48, **params})


def test_repeat_in_another_format_runs_no_decoder_query(client, cloud_id):
    cache = client.app.state.cache
    before = cache.nbytes
    first = mesh(client, cloud_id, format="ply")
    assert first.status_code == 200
    decoded = int(first.headers["x-decoder-queries"])
    assert decoded > 0
    assert cache.nbytes >= before + 12 * decoded  # int64 key + float32 value per voxel, counted
    again = mesh(client, cloud_id, format="ply")
    other = mesh(client, cloud_id, format="stl")
    assert again.headers["x-decoder-queries"] == other.headers["x-decoder-queries"] == "0"
    assert again.content == first.content  # bytes with and without the cache are identical
    assert other.status_code == 200 and other.headers["x-mesh-faces"] == first.headers[
        "x-mesh-faces"]


def test_finer_mesh_runs_only_the_new_queries(client, cloud_id):
    coarse = mesh(client, cloud_id, resolution=32)
    fine = mesh(client, cloud_id, resolution=64)
    assert 0 < int(fine.headers["x-decoder-queries"])
    client.delete(f"/v1/clouds/{cloud_id}")
    client.post("/v1/clouds", files={"file": ("sphere.ply", ply_bytes(CLOUD))})
    cold = mesh(client, cloud_id, resolution=64)
    assert (int(fine.headers["x-decoder-queries"]) ==
            int(cold.headers["x-decoder-queries"]) - int(coarse.headers["x-decoder-queries"]))
    assert fine.content == cold.content


def test_a_mesh_at_256_after_one_at_128_runs_no_decoder_query(client, cloud_id):
    """Above 128 the finest level is interpolated from the decoded level below
    (``meshing.INTERPOLATED_FROM``): 256 needs only 128's values, all cached by then."""
    at_128 = mesh(client, cloud_id, resolution=128)
    at_256 = mesh(client, cloud_id, resolution=256)
    assert at_128.status_code == at_256.status_code == 200
    assert int(at_128.headers["x-decoder-queries"]) > 0
    assert at_256.headers["x-decoder-queries"] == "0"
    assert int(at_256.headers["x-mesh-faces"]) > 3 * int(at_128.headers["x-mesh-faces"])


def test_etag_answers_if_none_match_with_304(client, cloud_id):
    first = mesh(client, cloud_id, format="glb")
    etag = first.headers["etag"]
    assert etag.startswith('W/"') and first.headers["cache-control"] == "public, no-cache"
    unchanged = client.get(f"/v1/clouds/{cloud_id}/mesh",
                           params={"resolution": 48, "format": "glb"},
                           headers={"If-None-Match": etag})
    assert unchanged.status_code == 304 and unchanged.content == b""
    assert unchanged.headers["etag"] == etag
    # Another parameter is another mesh: another ETag, a full answer.
    other = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 48, "format": "ply"},
                       headers={"If-None-Match": etag})
    assert other.status_code == 200 and other.headers["etag"] != etag
    region = client.get(f"/v1/clouds/{cloud_id}/mesh",
                        params={"resolution": 48, "region": "8,-7,3,12,-3,5"},
                        headers={"If-None-Match": etag})
    assert region.status_code == 200 and region.headers["etag"] != etag
    # A deleted cloud is gone, whatever the client holds.
    client.delete(f"/v1/clouds/{cloud_id}")
    gone = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 48, "format": "glb"},
                      headers={"If-None-Match": etag})
    assert gone.status_code == 404


def test_etag_names_the_meshing_rules(client, cloud_id, monkeypatch):
    """The same cloud, model and parameters meshed under other rules is another mesh."""
    etag = mesh(client, cloud_id, format="glb").headers["etag"]
    app_state = client.app.state
    monkeypatch.setattr(app_state, "mesh_options",
                        app_state.mesh_options.replace(min_open_directions=7))
    changed = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 48, "format": "glb"},
                         headers={"If-None-Match": etag})
    assert changed.status_code == 200 and changed.headers["etag"] != etag


def test_a_mesh_is_the_same_bytes_whatever_was_meshed_before(client):
    """The int8 decoder quantises per batch, so values decoded for a region differ in their last
    bits from the whole mesh's: region requests must not change the whole mesh (or a region)
    that an unchanged ETag names."""
    cloud = ply_bytes(sphere_cloud(6000, seed=31))
    regions = ["8,-7,1,10.2,-4.8,3.2", "9.6,-7,1,12,-4.4,5", "8,-5,2,12,-3,4"]  # centre 10,-5,3

    def fresh_id():
        created = client.post("/v1/clouds", files={"file": ("sphere.ply", cloud)})
        assert created.status_code in (200, 201), created.text
        return created.json()["id"]

    cloud_id = fresh_id()
    whole = mesh(client, cloud_id, resolution=128, format="ply")
    region = mesh(client, cloud_id, resolution=128, format="ply", region=regions[0])
    client.delete(f"/v1/clouds/{cloud_id}")
    cloud_id = fresh_id()
    for box in regions:
        assert mesh(client, cloud_id, resolution=128, format="ply", region=box).status_code == 200
    after_regions = mesh(client, cloud_id, resolution=128, format="ply")
    region_after_whole = mesh(client, cloud_id, resolution=128, format="ply", region=regions[0])
    client.delete(f"/v1/clouds/{cloud_id}")
    assert after_regions.headers["etag"] == whole.headers["etag"]
    assert after_regions.content == whole.content
    assert region_after_whole.headers["etag"] == region.headers["etag"]
    assert region_after_whole.content == region.content
