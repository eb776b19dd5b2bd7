"""The engine with the shipped graphs: reconstruction quality on synthetic shapes, frames and
units, resolution, regions, encodings as bytes, every refused input, refused graphs."""
from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from conftest import REPO, chamfer_distance, largest_component, sample_cloud, two_holed_box_mesh

from surfr.model import engine as engine_module
from surfr.mesh.sight import hidden_cavities
from surfr.mesh.level_store import BuiltLevels
from surfr.mesh.surface_level import surface_level_sample
from surfr.options import DEFAULT_MESH
from surfr.model.artifacts import DEFAULT_PRECISION, ModelIntegrityError
from surfr.model.encoding import Encoding
from surfr.model.engine import Engine
from surfr.errors import InputError
from surfr.model.lattice import ValueLattice
from surfr.mesh.region import Region

GRAPH_FILES = tuple(entry["file"] for entry in json.loads(
    (REPO / "model_artifacts" / "model.json").read_text())["graphs"].values())
"""Every graph on the shipped card (the tile context's too, where the model has one)."""

QUALITY_RESOLUTION = 64


@pytest.fixture(scope="module")
def sphere_encoding(engine, sphere) -> Encoding:
    return engine.encode(sphere.points)


@pytest.fixture(scope="module")
def fp32_engine() -> Engine:
    return Engine(threads=2, precision="fp32")


@pytest.fixture(scope="module")
def sphere_mesh_32(engine, sphere_encoding):
    return engine.mesh(sphere_encoding, 32)


@pytest.mark.parametrize("shape_name", ["sphere", "torus", "holed_box"])
def test_synthetic_shapes_reconstruct_watertight_and_close(engine, shape_name, request):
    """The holed box passes thanks to the line-of-sight rules (``hidden_cavities``
    fills the decoder's bubbles under its flat faces; CD 0.042 → 0.021 at 64)."""
    shape = request.getfixturevalue(shape_name)
    result = engine.mesh(engine.encode(shape.points), QUALITY_RESOLUTION)
    mesh = result.to_trimesh()
    assert mesh.is_watertight  # a closed sign grid with the border outside
    assert mesh.volume > 0  # outward normals
    voxel = 1.0 / QUALITY_RESOLUTION  # the shapes have largest side 1
    floor = chamfer_distance(shape.mesh, shape.mesh, seed=1)  # sampling alone, ≈ 0.012
    chamfer = chamfer_distance(mesh, shape.mesh)
    # Threshold: the sampling floor plus one voxel. The paper reaches CD 0.015 at 128 on Famous
    # (floor included), scans of far harder shapes; clean samples of these primitives at 64
    # should be off by well under a voxel on average, and a wrong sign anywhere in the band
    # (extra sheets, a filled hole) costs more than a voxel.
    assert chamfer < floor + voxel, f"{shape.name}: CD {chamfer:.4f}, floor {floor:.4f}"


@pytest.mark.parametrize("shape_name", ["sphere", "torus"])
def test_synthetic_shapes_keep_their_topology(fp32_engine, shape_name, request):
    """On the checkpoint's own arithmetic: int8's activation scales are per decoder run, so a
    borderline handle can come and go with how the queries fall into batches (torus: Euler
    -4, -2 or 0 at batch sizes 4096, 512 and 1024 with the 160k model; fp32: -2 at all).
    The torus's extra handle is gone since model 2026.12.15-237712. The holed box has its own
    tests below, over eight clouds."""
    shape = request.getfixturevalue(shape_name)
    mesh = fp32_engine.mesh(fp32_engine.encode(shape.points), QUALITY_RESOLUTION).to_trimesh()
    assert largest_component(mesh).euler_number == 2 - 2 * shape.genus  # the hole survives


HOLED_BOX_SEEDS = tuple(range(3, 11))
MAX_EXTRA_HANDLES_PER_CLOUD = 1.5
"""The holed box's extra handles (small tunnels by the hole's wall and under the flat faces),
mean over ``HOLED_BOX_SEEDS``: 0.5 with model 442960, 1.1 with 421168 before it; 1.25 and 2.9
with the rejected 461568 and 456336 (docs/results.md, *Topology*). One cloud's count is a
lottery (3 of 8 clouds came out exact with 421168, 6 of 8 with 442960), so the bar is on the
mean."""


@pytest.fixture(scope="module")
def holed_box_meshes(fp32_engine, holed_box) -> list:
    """Meshes at 64 of eight clouds of the holed box (seed 3 is the fixture's own cloud)."""
    return [fp32_engine.mesh(fp32_engine.encode(sample_cloud(holed_box.mesh, seed=seed)),
                             QUALITY_RESOLUTION).to_trimesh() for seed in HOLED_BOX_SEEDS]


def test_holed_box_keeps_its_hole_open_on_every_cloud(holed_box_meshes):
    """The through hole (diameter 0.36 along z) stays open: a line down its axis meets no
    face, and the largest component has at least the box's one handle."""
    import open3d as o3d
    for seed, mesh in zip(HOLED_BOX_SEEDS, holed_box_meshes):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        axis = o3d.core.Tensor(np.array([[0.0, 0.0, -1.0, 0.0, 0.0, 1.0]], np.float32))
        assert not np.isfinite(scene.cast_rays(axis)["t_hit"].numpy()).any(), seed
        assert largest_component(mesh).euler_number <= 0, seed


def test_holed_box_extra_handles_stay_few(holed_box, holed_box_meshes):
    """A regression bar on the small extra handles, over the eight clouds."""
    genus = [(2 - largest_component(mesh).euler_number) // 2 for mesh in holed_box_meshes]
    extra = [g - holed_box.genus for g in genus]
    assert np.mean(extra) <= MAX_EXTRA_HANDLES_PER_CLOUD, genus


def test_holed_box_has_exactly_its_one_handle_on_every_cloud(holed_box, holed_box_meshes):
    for mesh in holed_box_meshes:
        assert largest_component(mesh).euler_number == 2 - 2 * holed_box.genus


@pytest.mark.xfail(strict=True, reason="the model webs a through hole that is oblique to its "
                   "cell grids (docs/results.md, Topology): Euler -34 ... -74 in five poses")
def test_turned_holed_box_keeps_its_hole(fp32_engine, holed_box):
    """The holed box of the test above, turned off the grid axes: a CAD part as scanned in an
    arbitrary pose. The hole fills with webs (all the area off the truth lies in it), which
    the lines of sight do not clear: none of their 26 grid directions runs along the hole."""
    turn = Rotation.from_euler("xyz", [30, 40, 20], degrees=True).as_matrix()
    points = (holed_box.points - holed_box.points.mean(axis=0)) @ turn.T
    mesh = fp32_engine.mesh(fp32_engine.encode(points), QUALITY_RESOLUTION).to_trimesh()
    assert largest_component(mesh).euler_number == 2 - 2 * holed_box.genus


@pytest.mark.xfail(strict=True, reason="the decoder leaves tunnels in the wall around holes "
                   "0.24 across (docs/results.md, Topology): Euler -30 ... -110 against -2")
def test_two_holed_box_keeps_its_two_handles(fp32_engine):
    """A box 0.3 thick with two through holes 0.24 across: genus 2. The holes stay open, but
    the material around them comes back with tunnels at mid-depth."""
    points = sample_cloud(two_holed_box_mesh(), seed=4)
    mesh = fp32_engine.mesh(fp32_engine.encode(points), QUALITY_RESOLUTION).to_trimesh()
    assert largest_component(mesh).euler_number == -2


def test_scaled_and_shifted_cloud_gives_the_scaled_and_shifted_mesh(engine, sphere,
                                                                    sphere_mesh_32):
    scale, shift = 2.5, np.array([10.0, -3.0, 7.0])
    moved = engine.mesh(engine.encode(sphere.points * scale + shift), 32)
    np.testing.assert_array_equal(moved.faces, sphere_mesh_32.faces)
    np.testing.assert_allclose(moved.vertices, sphere_mesh_32.vertices * scale + shift,
                               rtol=0, atol=1e-9 * scale)


def test_sdf_is_in_input_units_and_frame(engine, sphere, sphere_encoding):
    scale, shift = 2.5, np.array([10.0, -3.0, 7.0])
    moved = engine.encode(sphere.points * scale + shift)
    queries = np.random.default_rng(0).uniform(-0.6, 0.6, (300, 3))
    original = engine.sdf(sphere_encoding, queries)
    assert original.shape == (300,) and original.dtype == np.float64
    np.testing.assert_allclose(engine.sdf(moved, queries * scale + shift), original * scale,
                               rtol=1e-5, atol=1e-6)


def test_sdf_is_negative_inside_positive_outside(engine, sphere_encoding):
    sdf = engine.sdf(sphere_encoding, np.array([[0.0, 0.0, 0.0], [0.45, 0.45, 0.45]]))
    assert sdf[0] < 0 < sdf[1]


def test_higher_resolution_gives_more_detail(engine, sphere_encoding, sphere_mesh_32):
    fine = engine.mesh(sphere_encoding, 64)
    assert len(fine.faces) > 2.5 * len(sphere_mesh_32.faces)  # surface area in voxels: ×4

    def median_edge(result):
        return np.median(result.to_trimesh().edges_unique_length)

    assert 0.4 < median_edge(fine) / median_edge(sphere_mesh_32) < 0.6  # half the voxel


def test_region_meshes_only_that_region_at_its_own_resolution(engine, sphere_encoding,
                                                              sphere_mesh_32):
    lo, hi = np.array([-0.3, -0.3, 0.2]), np.array([0.3, 0.3, 0.6])
    region = engine.mesh(sphere_encoding, 32, region=Region.parse((*lo, *hi)))
    assert len(region.faces) > 0
    clipped_hi = np.minimum(hi, 0.5 + 0.05)  # the cloud's box grown by 5%
    voxel = (clipped_hi - lo).max() / 32
    assert np.all(region.vertices >= lo - voxel) and np.all(region.vertices <= clipped_hi + voxel)
    edge = np.median(region.to_trimesh().edges_unique_length)
    assert edge < 0.8 * np.median(sphere_mesh_32.to_trimesh().edges_unique_length)
    # The part of the sphere in the box: its cap, within a voxel of the true radius.
    assert np.median(np.abs(np.linalg.norm(region.vertices, axis=1) - 0.5)) < voxel


def test_timings_of_every_stage(sphere_encoding, sphere_mesh_32):
    assert sphere_encoding.timings["encode"] > 0
    assert {"grid", "knn", "decode", "sign_propagation", "marching_cubes",
            "total"} <= set(sphere_mesh_32.timings)
    assert sphere_mesh_32.num_queries > 0


def test_encoding_round_trips_through_bytes(engine, sphere_encoding, sphere_mesh_32):
    data = sphere_encoding.to_bytes()
    dense_cells = sum(c.nbytes for c in sphere_encoding.cell_features)
    assert len(data) < sphere_encoding.nbytes - dense_cells / 2  # empty cells are not stored
    restored = Encoding.from_bytes(data)
    assert restored.model_version == engine.model_version
    np.testing.assert_array_equal(restored.points, sphere_encoding.points)
    for a, b in zip(restored.cell_features + restored.point_features,
                    sphere_encoding.cell_features + sphere_encoding.point_features):
        np.testing.assert_array_equal(a, b)
    again = engine.mesh(restored, 32)
    np.testing.assert_array_equal(again.faces, sphere_mesh_32.faces)
    np.testing.assert_array_equal(again.vertices, sphere_mesh_32.vertices)


@pytest.mark.parametrize("corrupt", [b"", b"not an encoding", "truncated", "flipped"])
def test_corrupt_encoding_bytes_are_refused(sphere_encoding, corrupt):
    data = sphere_encoding.to_bytes()
    if corrupt == "truncated":
        corrupt = data[: len(data) // 2]
    elif corrupt == "flipped":
        corrupt = bytearray(data)
        corrupt[100:140] = b"\xff" * 40
        corrupt = bytes(corrupt)
    with pytest.raises(InputError):
        Encoding.from_bytes(corrupt)


def test_encoding_of_another_model_version_is_refused(engine, sphere_encoding):
    stale = dataclasses.replace(sphere_encoding, model_version="0-old")
    with pytest.raises(InputError, match="encode the cloud again"):
        engine.mesh(stale, 32)


def bad_clouds() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    good = rng.normal(size=(100, 3))
    with_nan, with_inf = good.copy(), good.copy()
    with_nan[7, 1] = np.nan
    with_inf[3, 2] = np.inf
    line = np.linspace(0, 1, 50)[:, None] * np.array([[1.0, 2.0, -0.5]]) + [3.0, 1.0, 2.0]
    return {"15 points": good[:15], "NaN": with_nan, "inf": with_inf,
            "zero extent": np.tile([[1.0, 2.0, 3.0]], (40, 1)), "collinear": line,
            "two columns": good[:, :2], "text": np.array([["a", "b", "c"]] * 20),
            "overflowing extent": good / np.abs(good).max() * 1.5e308}


@pytest.mark.parametrize("name", list(bad_clouds()))
def test_bad_clouds_are_refused(engine, name):
    with pytest.raises(InputError):
        engine.encode(bad_clouds()[name])


def test_sixteen_points_and_flat_clouds_are_accepted(engine):
    rng = np.random.default_rng(1)
    engine.encode(rng.normal(size=(16, 3)))
    flat = np.column_stack([rng.uniform(size=(200, 2)), np.zeros(200)])
    engine.encode(flat)  # a planar scan has a surface


@pytest.mark.parametrize("resolution", [31, 513])
def test_resolution_out_of_range_is_refused(engine, sphere_encoding, resolution):
    with pytest.raises(InputError, match="resolution"):
        engine.mesh(sphere_encoding, resolution)


@pytest.mark.parametrize("region", [
    (2.0, 2.0, 2.0, 3.0, 3.0, 3.0),     # beyond the cloud
    (-0.1, -0.1, -0.1, 0.1, 0.1, 0.1),  # inside the sphere: none of its points
    (0.0, 0.0, 0.0, 0.1, 0.1),          # five numbers
    (0.3, 0.0, 0.0, 0.1, 0.1, 0.1),     # xmax < xmin
    (0.0, 0.0, 0.0, np.nan, 0.1, 0.1),
])
def test_bad_regions_are_refused(engine, sphere_encoding, region):
    with pytest.raises(InputError, match="region"):
        engine.mesh(sphere_encoding, 32, region=Region.parse(region))


def test_bad_sdf_queries_are_refused(engine, sphere_encoding):
    with pytest.raises(InputError):
        engine.sdf(sphere_encoding, np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(InputError):
        engine.sdf(sphere_encoding, np.zeros((4, 2)))


@pytest.fixture
def artifacts_copy(tmp_path):
    for name in (*GRAPH_FILES, "model.json"):
        shutil.copy(REPO / "model_artifacts" / name, tmp_path / name)
    return tmp_path


def test_copied_artifacts_load(artifacts_copy):
    assert Engine(artifacts=artifacts_copy).model_version == Engine().model_version


def test_artifacts_folder_may_be_named_by_a_string(artifacts_copy):
    assert Engine(artifacts=str(artifacts_copy)).model_version == Engine().model_version


@pytest.mark.parametrize("graph", GRAPH_FILES)
def test_tampered_graph_is_refused(artifacts_copy, graph):
    path = artifacts_copy / graph
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    precision = ("int8" if ".int8." in graph else DEFAULT_PRECISION if graph.endswith("cells.onnx")
                 else "fp32")
    with pytest.raises(ModelIntegrityError, match="sha256"):   # the graphs the engine runs
        Engine(artifacts=artifacts_copy, precision=precision)


def test_missing_graph_is_refused(artifacts_copy):
    (artifacts_copy / "decoder.onnx").unlink()
    with pytest.raises(ModelIntegrityError, match="missing"):
        Engine(artifacts=artifacts_copy, precision="fp32")


def test_engine_finds_the_graphs_as_package_data():
    import importlib.resources

    root = importlib.resources.files("surfr.model_artifacts")
    assert (root / "encoder.onnx").is_file() and (root / "decoder.onnx").is_file()
    assert Engine().model_card["graphs"]["decoder"]["file"] == "decoder.onnx"


@pytest.fixture(scope="module")
def int8_artifacts(tmp_path_factory):
    """A copy of the shipped graphs with the int8 graphs made and recorded on its card."""
    from export.quantize import main as quantize

    folder = tmp_path_factory.mktemp("int8")
    for name in (*GRAPH_FILES, "model.json"):
        shutil.copy(REPO / "model_artifacts" / name, folder / name)
    quantize(["--artifacts", str(folder)])
    return folder


def test_int8_decoder_loads_and_matches_fp32(int8_artifacts, sphere):
    """The int8 graphs are quantised copies of the fp32 ones, not another network; each engine
    encodes the cloud itself. The SDF is a distance head's |d| with the sign head's sign, so they
    are compared apart: |SDF| within 0.8 % of the cloud's size on 99 % of the queries and 2.5 %
    on all (int8 weight steps are 1/127 of each channel's range; model 2026.12.15-237712 measured
    p99 0.30 %, max 0.74 %), and the sign the same on 99 % of the queries (measured 99.87 %)."""
    fp32 = Engine(artifacts=int8_artifacts, threads=2, precision="fp32")
    int8 = Engine(artifacts=int8_artifacts, threads=2, precision="int8")
    assert int8.model_version == fp32.model_version
    queries = sphere.points + np.random.default_rng(0).normal(0.0, 0.03, sphere.points.shape)
    reference = fp32.sdf(fp32.encode(sphere.points), queries)
    quantised = int8.sdf(int8.encode(sphere.points), queries)
    error = np.abs(np.abs(quantised) - np.abs(reference))  # the sphere's largest side is 1
    assert np.quantile(error, 0.99) < 0.008 and error.max() < 0.025
    assert np.mean(np.sign(quantised) == np.sign(reference)) > 0.99
    assert not np.array_equal(quantised, reference)


@pytest.mark.parametrize("graph, float_layers, int8_layers", [
    ("decoder", {"/head/head.8/Gemm/MatMul"}, 5),   # int8: ffn ×2, head ×3
    ("encoder", set(), 9)])                          # int8: the cell MLPs, 3 layers × 3 scales
def test_int8_graphs_keep_the_sensitive_layers_float(int8_artifacts, tmp_path, graph,
                                                     float_layers, int8_layers):
    """The layers ``INT8_GRAPHS`` names (and the decoder's 64 → 2 output) stay float32 MatMuls;
    every other MatMul is int8 (MatMulInteger); a layer name the graph lacks is an error, not a
    silent all-int8 graph."""
    import onnx

    from export.quantize import INT8_GRAPHS, quantize_graph

    spec = INT8_GRAPHS[graph]
    nodes = onnx.load(int8_artifacts / spec.file).graph.node
    assert {node.name for node in nodes if node.op_type == "MatMul"} == {*spec.keep_float,
                                                                          *float_layers}
    assert sum(node.op_type == "MatMulInteger" for node in nodes) == int8_layers
    with pytest.raises(ValueError, match="not in"):
        quantize_graph(int8_artifacts / f"{graph}.onnx", tmp_path / "bad.onnx",
                       keep_float=("/no/such/MatMul",))


@pytest.mark.parametrize("graph", ["encoder", "decoder"])
def test_int8_graph_is_refused_when_absent_or_tampered(artifacts_copy, int8_artifacts, graph):
    (artifacts_copy / f"{graph}.int8.onnx").unlink()
    with pytest.raises(ModelIntegrityError, match=f"{graph}_int8"):
        Engine(artifacts=artifacts_copy, precision="int8")
    for name in (*GRAPH_FILES, "model.json"):
        shutil.copy(int8_artifacts / name, artifacts_copy / name)
    path = artifacts_copy / f"{graph}.int8.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ModelIntegrityError, match="sha256"):
        Engine(artifacts=artifacts_copy, precision="int8")
    with pytest.raises(ValueError, match="precision"):
        Engine(artifacts=artifacts_copy, precision="fp16")


def test_card_without_scales_and_k_is_refused(artifacts_copy):
    """The engine reads the model contract from the card: no fallback values."""
    card_path = artifacts_copy / "model.json"
    card = json.loads(card_path.read_text())
    del card["architecture"]["k"]
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelIntegrityError, match="scales and k"):
        Engine(artifacts=artifacts_copy)


def test_graphs_of_other_scales_are_refused(artifacts_copy):
    card_path = artifacts_copy / "model.json"
    card = json.loads(card_path.read_text())
    card["architecture"]["scales"] = [1, 4, 8]
    card_path.write_text(json.dumps(card))
    with pytest.raises(ModelIntegrityError, match="model contract"):
        Engine(artifacts=artifacts_copy)


# ------------------------------------------------------------------- chunked encoding, caching

def test_chunked_encoding_equals_one_chunk(fp32_engine, sphere, monkeypatch):
    """The per-cell max is taken outside the graph, chunk by chunk: the same encoding whatever
    the chunk size (point features may differ in the last float bit between batch sizes; fp32:
    the int8 encoder quantises its activations per chunk)."""
    whole = fp32_engine.encode(sphere.points)
    monkeypatch.setattr(engine_module, "ENCODE_CHUNK", 1000)
    chunked = fp32_engine.encode(sphere.points)
    for a, b in zip(whole.cell_rows, chunked.cell_rows):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(whole.point_features + whole.cell_features + whole.cell_projections,
                    chunked.point_features + chunked.cell_features + chunked.cell_projections):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert len(whole.cell_features[-1]) - 1 == np.count_nonzero(whole.cell_rows[-1]) > 1


def test_batches_decoded_side_by_side_equal_one_worker(engine, sphere_encoding):
    """Decoder batches run in parallel, each on one thread: every query's value is the one a
    single worker gives, in its own place (the queries span several batches and a ragged last)."""
    serial = Engine(threads=1)
    assert serial.workers == 1 and engine.workers == 2
    count = 3 * engine_module.DECODE_BATCH + 77
    queries = np.random.default_rng(5).uniform(-0.6, 0.6, (count, 3))
    parallel_sdf = engine.sdf(sphere_encoding, queries)
    np.testing.assert_array_equal(parallel_sdf, serial.sdf(sphere_encoding, queries))
    radius = np.linalg.norm(queries, axis=1)  # the unit sphere's radius is 0.5
    assert (parallel_sdf[radius < 0.4] < 0).all() and (parallel_sdf[radius > 0.6] > 0).all()


@pytest.fixture
def fresh_encoding(engine, sphere) -> Encoding:
    return engine.encode(sphere.points)


def test_same_mesh_again_runs_no_decoder_query(engine, fresh_encoding):
    """Again at 64: no decoder query, and no voxel even read from the values but the cloud's
    surface-level points (the lattice kept the 32 and 64 levels built, ``BuiltLevels``):
    the same bytes. A lattice that went through bytes (Redis) holds the values but no built
    level: it reads them all, the same mesh again."""
    first = engine.mesh(fresh_encoding, 64)
    again = engine.mesh(fresh_encoding, 64)
    assert first.decoder_queries == first.num_queries > 0
    assert again.decoder_queries == 0
    assert again.num_queries == len(surface_level_sample(fresh_encoding.points, options=DEFAULT_MESH))
    np.testing.assert_array_equal(again.vertices, first.vertices)
    np.testing.assert_array_equal(again.faces, first.faces)
    assert len(fresh_encoding.values) == first.num_queries
    assert fresh_encoding.nbytes > sum(a.nbytes for a in fresh_encoding.arrays())

    values_alone = ValueLattice.from_bytes(fresh_encoding.values.to_bytes())
    assert values_alone.nbytes < fresh_encoding.values.nbytes  # the built 32 level counted
    fresh_encoding.values = values_alone
    rebuilt = engine.mesh(fresh_encoding, 64)
    assert rebuilt.decoder_queries == 0 and rebuilt.num_queries == first.num_queries
    np.testing.assert_array_equal(rebuilt.vertices, first.vertices)
    np.testing.assert_array_equal(rebuilt.faces, first.faces)


def test_built_levels_are_kept_per_field_and_for_whole_clouds_only(engine, fresh_encoding):
    """An ensemble's mean is another field: it builds its own levels, so its mesh after the
    single model's is the one from the same values without the single model's built levels;
    and a region keeps none (one set per box would pile up)."""
    engine.mesh(fresh_encoding, 64)
    values_after_single = fresh_encoding.values.to_bytes()
    ensemble = engine.mesh(fresh_encoding, 64, ensemble=2)
    fresh_encoding.values = ValueLattice.from_bytes(values_after_single)
    without_levels = engine.mesh(fresh_encoding, 64, ensemble=2)
    np.testing.assert_array_equal(ensemble.vertices, without_levels.vertices)
    np.testing.assert_array_equal(ensemble.faces, without_levels.faces)
    assert ensemble.num_queries == without_levels.num_queries    # its 32 level built too
    assert engine.mesh(fresh_encoding, 64, ensemble=2).num_queries < ensemble.num_queries
    region = Region.parse((-0.5, -0.5, -0.5, 0.0, 0.0, 0.0))
    first = engine.mesh(fresh_encoding, 64, region=region)
    again = engine.mesh(fresh_encoding, 64, region=region)
    assert again.decoder_queries == 0 and again.num_queries == first.num_queries


def test_finer_mesh_decodes_only_new_voxels_and_equals_a_cold_one(engine, fresh_encoding):
    """64 after 32 starts from the 32 mesh's level, held built: it decodes, and asks, only the
    64 level's voxels (every voxel a cold 64 mesh asks but the 32 mesh's)."""
    coarse = engine.mesh(fresh_encoding, 32)
    fine = engine.mesh(fresh_encoding, 64)
    cold = engine.mesh(fresh_encoding, 64, use_cache=False)
    assert cold.decoder_queries == cold.num_queries
    assert fine.decoder_queries == cold.num_queries - coarse.num_queries > 0
    # and the cloud's surface-level points, whose values the 32 mesh decoded
    points_asked = len(surface_level_sample(fresh_encoding.points, options=DEFAULT_MESH))
    assert fine.num_queries == fine.decoder_queries + points_asked
    np.testing.assert_array_equal(fine.vertices, cold.vertices)
    np.testing.assert_array_equal(fine.faces, cold.faces)


def test_region_inside_a_cached_mesh_decodes_little(fresh_encoding):
    """A region at the same lattice as a mesh already made reuses its values: only voxels near
    the region's own border (where its sign propagation differs) are new. fp32: the int8
    decoder quantises activations per batch, so its values move by ~1% of a voxel with their
    batch-mates (the same surface within that)."""
    engine = Engine(threads=2, precision="fp32")
    engine.mesh(fresh_encoding, 64)
    region = Region.parse((-0.5, -0.5, -0.5, 0.0, 0.0, 0.0))  # half the cloud: lattice 64
    cached = engine.mesh(fresh_encoding, 32, region=region)
    cold = engine.mesh(fresh_encoding, 32, region=region, use_cache=False)
    assert cached.decoder_queries < 0.2 * cold.decoder_queries
    # Cached values were decoded in other batches, which may change their last float bit
    # (onnxruntime's kernels are not bitwise batch-invariant): the same surface, not the same
    # bytes. Whole-cloud meshes evaluate in the same batches with or without the cache (above).
    assert abs(len(cached.faces) - len(cold.faces)) <= 0.01 * len(cold.faces)
    distance, _ = cKDTree(cold.vertices).query(cached.vertices)
    assert distance.max() < 1e-4


def test_values_of_another_decoder_are_not_used(engine, fresh_encoding):
    engine.mesh(fresh_encoding, 32)
    other = Engine(threads=2)
    other.graphs_id = f"{other.model_version}/another-precision"
    assert other.mesh(fresh_encoding, 32).decoder_queries > 0


def test_upload_order_does_not_change_the_mesh(fp32_engine, torus):
    """The encoding keeps its points in cell order, whatever the upload's: a shuffled cloud
    gives the same points and the same mesh (fp32: the int8 encoder's activation ranges are per
    chunk, and the points of a cell that a chunk boundary splits depend on the upload order)."""
    shuffled = torus.points[np.random.default_rng(3).permutation(len(torus.points))]
    plain, moved = fp32_engine.encode(torus.points), fp32_engine.encode(shuffled)
    np.testing.assert_array_equal(np.sort(plain.points, axis=0), np.sort(moved.points, axis=0))
    a, b = fp32_engine.mesh(plain, 48), fp32_engine.mesh(moved, 48)
    assert len(a.faces) > 100
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6)
    np.testing.assert_array_equal(a.faces, b.faces)


class _ModelFrameDecoder:
    """Stands in for the decoder session: an analytic SDF of the model-frame queries."""

    def __init__(self, sdf):
        self.sdf = sdf

    def run(self, outputs, feed):
        sdf = self.sdf(feed["queries"]).astype(np.float32)
        return [{"sdf": sdf, "sign_logit": np.sign(sdf) * 100.0}[name] for name in outputs]


def test_warm_up_meshes_the_sphere_with_the_shipped_model():
    engine = Engine(threads=2)
    assert engine.warm_up() > 0.0


@pytest.mark.parametrize("sdf, message", [
    (lambda q: np.ones(len(q)), "no surface"),                          # everything outside
    (lambda q: np.linalg.norm(q, axis=1) - 0.84, "radius"),  # 7 % inside the points (at 0.90)
])
def test_warm_up_refuses_a_model_that_cannot_mesh_a_sphere(sdf, message):
    engine = Engine(threads=1)
    engine.sessions("object").decoder = _ModelFrameDecoder(sdf)
    with pytest.raises(ModelIntegrityError, match=message):
        engine.warm_up()
