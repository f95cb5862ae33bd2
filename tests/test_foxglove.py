"""What Foxglove is given to draw: map heights, the ego box, filled drivable areas (our ear clipping), the inspect
export's camera and transform coverage, the MCAP writer options, and the shipped layout's topics."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline.geometry_triangulate import ring_area_m2, triangle_areas_m2, triangulate_ring
from pipeline.log import LogValidationError, read_log, read_log_camera, write_log
from pipeline.log.write import _write_log, ground_below_base_link_m
from pipeline.types import EgoSpec, MapData, MapPolygon
from tests.conftest import make_straight_log

REPO = Path(__file__).resolve().parents[1]
AV2_DIR = REPO.parent / "shared" / "data" / "av2"


def _av2_dirs() -> list[Path]:
    dirs = sorted(d for d in AV2_DIR.iterdir() if d.is_dir()) if AV2_DIR.is_dir() else []
    if not dirs:
        pytest.skip(f"no Argoverse 2 sample logs in {AV2_DIR}")
    pytest.importorskip("pyarrow")
    return dirs


def _messages(path: Path, topic: str) -> list[tuple[int, object]]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(m.log_time, d) for _, _, m, d in reader.iter_decoded_messages(topics=[topic])]


def _inside(xy: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd ray casting (test oracle, independent of the triangulation)."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    a, b = xy[None, :, :], np.roll(xy, -1, axis=0)[None, :, :]
    cross = (a[..., 1] > y) != (b[..., 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = a[..., 0] + (y - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
    return np.sum(cross & (x < xi), axis=1) % 2 == 1


def _check_triangulation(xy: np.ndarray, expect_n: int | None = None) -> np.ndarray:
    tri = triangulate_ring(xy)
    assert tri.dtype == np.int64 and tri.ndim == 2 and tri.shape[1] == 3
    assert np.all((tri >= 0) & (tri < len(xy)))
    areas = triangle_areas_m2(xy, tri)
    assert np.all(areas > 0)  # counter-clockwise, none degenerate
    np.testing.assert_allclose(areas.sum(), abs(ring_area_m2(xy)), rtol=1e-9)
    if expect_n is not None:
        assert len(tri) == expect_n
    # every triangle lies inside the polygon (its centroid does; with the areas summing up, they tile it)
    assert np.all(_inside(xy, xy[tri].mean(axis=1)))
    return tri


# ------------------------------------------------------------------------------------------------ triangulation


def test_triangulate_convex_both_orientations():
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.column_stack([5 * np.cos(ang), 3 * np.sin(ang)]) + [1000.0, -2000.0]
    _check_triangulation(ring, expect_n=10)
    _check_triangulation(ring[::-1].copy(), expect_n=10)
    sq = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    tri = _check_triangulation(sq, expect_n=2)
    np.testing.assert_allclose(triangle_areas_m2(sq, tri).sum(), 4.0)


def test_triangulate_concave_rings():
    ell = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]], np.float64)
    _check_triangulation(ell, expect_n=4)
    _check_triangulation(ell[::-1].copy(), expect_n=4)
    comb = [(0.0, 0.0)]  # a comb: five teeth, deep notches
    for k in range(5):
        comb += [(2.0 * k + 1.0, 0.0), (2.0 * k + 1.0, 5.0), (2.0 * k + 1.5, 5.0), (2.0 * k + 1.5, 0.5)]
    comb += [(11.0, 0.5), (11.0, 6.0), (0.0, 6.0)]
    # (clipped notches leave the tooth bases collinear, so fewer than n - 2 triangles may tile it)
    assert len(_check_triangulation(np.array(comb))) <= len(comb) - 2
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    star = np.column_stack([np.where(np.arange(16) % 2, 1.0, 4.0) * np.cos(ang),
                            np.where(np.arange(16) % 2, 1.0, 4.0) * np.sin(ang)])
    _check_triangulation(star, expect_n=14)
    _check_triangulation(star[::-1].copy(), expect_n=14)


def test_triangulate_collinear_and_repeated_vertices():
    # a 2 x 2 square with midpoints on every side, a repeated vertex and the closing vertex repeated
    ring = np.array([[0, 0], [1, 0], [1, 0], [2, 0], [2, 1], [2, 2], [1, 2], [0, 2], [0, 1], [0, 0]], np.float64)
    tri = _check_triangulation(ring)
    np.testing.assert_allclose(triangle_areas_m2(ring, tri).sum(), 4.0)
    assert len(tri) <= 8 - 2  # 8 distinct vertices; the collinear ones add no zero-area triangles
    # a spike (the ring doubles back on itself) and a flat ring have no area to fill beyond the square's
    spike = np.array([[0, 0], [2, 0], [2, 1], [4, 1], [2, 1], [2, 2], [0, 2]], np.float64)
    np.testing.assert_allclose(triangle_areas_m2(spike, triangulate_ring(spike)).sum(), 4.0)
    assert triangulate_ring(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])).shape == (0, 3)
    assert triangulate_ring(np.array([[0.0, 0.0], [1.0, 1.0]])).shape == (0, 3)
    with pytest.raises(ValueError, match="finite"):
        triangulate_ring(np.array([[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]]))


@pytest.mark.parametrize("seed", range(4))
def test_triangulate_random_star_shaped_rings(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 400))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(5.0, 50.0, n)  # deep notches: most corners reflex
    ring = np.column_stack([r * np.cos(ang), r * np.sin(ang)]) + rng.uniform(-1e5, 1e5, 2)
    _check_triangulation(ring)
    _check_triangulation(ring[::-1].copy())


def test_triangulate_self_intersecting_ring_terminates():
    bowtie = np.array([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]])
    tri = triangulate_ring(bowtie)
    assert len(tri) <= 2 and np.all(triangle_areas_m2(bowtie, tri) > 0)


def test_triangulate_real_av2_drivable_areas():
    n_poly = 0
    for d in _av2_dirs():
        (path,) = sorted((d / "map").glob("log_map_archive_*.json"))
        for rec in json.loads(path.read_text())["drivable_areas"].values():
            xy = np.array([[p["x"], p["y"]] for p in rec["area_boundary"]], np.float64)
            if np.array_equal(xy[0], xy[-1]):
                xy = xy[:-1]
            tri = _check_triangulation(xy)
            assert len(tri) <= len(xy) - 2
            n_poly += 1
    assert n_poly == 8 + 13  # docs/av2.md: drivable polygons of the two sample logs


# ------------------------------------------------------------------------------------------------ log writer


def test_log_draws_filled_drivable_areas_and_the_ego_box(tmp_path):
    log = make_straight_log()
    path = tmp_path / "s.mcap"
    write_log(log, path)
    (t_da, da), = _messages(path, "/map/drivable_area")
    assert len(da.entities) == len(log.map.drivable)
    for ent, poly in zip(da.entities, log.map.drivable):
        tri = ent.triangles[0]
        pts = np.array([(p.x, p.y) for p in tri.points])
        np.testing.assert_array_equal(pts, poly.xy)
        idx = np.array(tri.indices, np.int64).reshape(-1, 3)
        np.testing.assert_allclose(triangle_areas_m2(pts, idx).sum(), abs(ring_area_m2(poly.xy)), rtol=1e-9)
        assert 0 < tri.color.a < 1 and ent.lines[0].type == ent.lines[0].LINE_LOOP  # outline kept for the reader
    (t_ego, upd), = _messages(path, "/markers/ego")
    assert t_ego == t_da == int(log.pose_time_ns[0])
    (ent,) = upd.entities
    cube = ent.cubes[0]
    assert ent.frame_id == "base_link" and ent.frame_locked and ent.id == "ego"
    assert (cube.size.x, cube.size.y, cube.size.z) == (log.ego.length_m, log.ego.width_m, log.ego.height_m)
    # rear-axle origin: the box centre is rear_axle_to_center_m ahead; the map has no heights, so the box stands
    # on base_link's own height
    assert cube.pose.position.x == log.ego.rear_axle_to_center_m and cube.pose.position.y == 0.0
    assert cube.pose.position.z == pytest.approx(0.5 * log.ego.height_m)
    # a box-centre origin puts the box on the origin
    write_log(log.replace(base_link_origin="box_center"), tmp_path / "c.mcap")
    cube = _messages(tmp_path / "c.mcap", "/markers/ego")[0][1].entities[0].cubes[0]
    assert cube.pose.position.x == 0.0
    assert read_log(tmp_path / "c.mcap").base_link_origin == "box_center"


def test_map_without_heights_follows_the_nearest_ego_pose(tmp_path):
    log = make_straight_log()
    xyz = log.ego_xyz_m.copy()
    xyz[:, 2] = 0.05 * xyz[:, 0]  # a 5 % climb
    log = log.replace(ego_xyz_m=xyz)
    write_log(log, tmp_path / "h.mcap")
    (_, lanes), = _messages(tmp_path / "h.mcap", "/map/lanes")
    for ent in lanes.entities:
        assert dict((kv.key, kv.value) for kv in ent.metadata)["z"] == "ego"
        pts = np.array([(p.x, p.y, p.z) for p in ent.lines[2].points])
        d = np.linalg.norm(pts[:, None, :2] - xyz[None, :, :2], axis=-1)
        np.testing.assert_array_equal(pts[:, 2], xyz[np.argmin(d, axis=1), 2])
    assert np.ptp([p.z for ent in lanes.entities for p in ent.lines[2].points]) > 1.0  # not one height for all
    back = read_log(tmp_path / "h.mcap")  # display heights are not map data: read back as unknown
    assert all(not ln.has_z for ln in back.map.lanes) and all(len(p.z_m) == 0 for p in back.map.drivable)


def test_map_heights_round_trip_and_are_validated(tmp_path):
    log = make_straight_log()
    ln = log.map.lanes[0]
    z_lane = [np.linspace(1.0, 2.0, len(xy)) for xy in (ln.left_xy, ln.right_xy, ln.center_xy)]
    lanes = (ln.__class__(**{**ln.__dict__, "left_z_m": z_lane[0], "right_z_m": z_lane[1],
                             "center_z_m": z_lane[2]}),) + log.map.lanes[1:]
    road = log.map.drivable[0]
    road_z = MapPolygon(road.poly_id, road.xy, road.layer, z_m=np.full(len(road.xy), 3.25))
    log = log.replace(map=MapData(drivable=(road_z,) + log.map.drivable[1:], lanes=lanes,
                                  crosswalks=log.map.crosswalks))
    write_log(log, tmp_path / "z.mcap")
    back = read_log(tmp_path / "z.mcap")
    np.testing.assert_array_equal(back.map.lanes[0].left_z_m, z_lane[0])
    np.testing.assert_array_equal(back.map.lanes[0].center_z_m, z_lane[2])
    np.testing.assert_array_equal(back.map.drivable[0].z_m, road_z.z_m)
    assert not back.map.lanes[1].has_z if len(lanes) > 1 else True

    # the writer refuses heights that do not match the points, or a lane with heights on one line only
    bad = log.replace(map=MapData(drivable=(MapPolygon("r", road.xy, z_m=np.zeros(2)),), lanes=lanes))
    with pytest.raises(ValueError, match="drivable polygon 'r' z_m must be empty or 4 finite heights"):
        write_log(bad, tmp_path / "bad.mcap")
    half = (ln.__class__(**{**ln.__dict__, "left_z_m": z_lane[0]}),)
    with pytest.raises(ValueError, match=r"lane .* right_z_m must be empty or"):
        write_log(log.replace(map=MapData(drivable=log.map.drivable, lanes=half)), tmp_path / "bad.mcap")

    # the reader: NaN heights marked as map heights are a problem naming the topic and the entity
    z_nan = z_lane[0].copy()
    z_nan[1] = np.nan
    nan_lane = (ln.__class__(**{**ln.__dict__, "left_z_m": z_nan, "right_z_m": z_lane[1],
                                "center_z_m": z_lane[2]}),)
    _write_log(log.replace(map=MapData(drivable=log.map.drivable, lanes=nan_lane)), tmp_path / "nan.mcap",
               check=False)
    with pytest.raises(LogValidationError) as err:
        read_log(tmp_path / "nan.mcap")
    msgs = [p.message for p in err.value.problems if p.topic == "/map/lanes"]
    assert msgs == [f"lane 'lane/{ln.lane_id}' left has NaN/inf heights (z) although metadata z='map'"]


def test_ground_below_base_link_from_map_heights():
    ego = EgoSpec()
    xyz = np.column_stack([np.arange(10.0), np.zeros(10), np.full(10, 5.3)])
    ring = np.array([[-5.0, -5.0], [15.0, -5.0], [15.0, 5.0], [-5.0, 5.0]])
    road = MapPolygon("r", ring, z_m=np.full(4, 5.0))
    assert ground_below_base_link_m(xyz, MapData(drivable=(road,)), ego) == pytest.approx(0.3)
    assert ground_below_base_link_m(xyz, MapData(drivable=(MapPolygon("r", ring),)), ego) == 0.0
    far = MapPolygon("r", ring + 100.0, z_m=np.full(4, 5.0))  # no map height near the path
    assert ground_below_base_link_m(xyz, MapData(drivable=(far,)), ego) == 0.0
    below = MapPolygon("r", ring, z_m=np.full(4, 9.0))  # a map 3.7 m above the ego: another datum, not used
    assert ground_below_base_link_m(xyz, MapData(drivable=(below,)), ego) == 0.0


def test_av2_map_keeps_its_heights_and_the_ego_box_stands_on_the_road(tmp_path):
    from pipeline.sources.av2 import import_av2_log

    for d in _av2_dirs():
        log = import_av2_log(d, render_camera=False)
        path = tmp_path / f"{d.name}.mcap"
        write_log(log, path)
        back = read_log(path)
        (src,) = sorted((d / "map").glob("log_map_archive_*.json"))
        data = json.loads(src.read_text())
        by_id = {str(r["id"]): r for r in data["lane_segments"].values()}
        assert len(back.map.lanes) == len(by_id)
        for ln in back.map.lanes:
            rec = by_id[ln.lane_id]
            np.testing.assert_array_equal(ln.left_z_m, [p["z"] for p in rec["left_lane_boundary"]])
            np.testing.assert_array_equal(ln.right_z_m, [p["z"] for p in rec["right_lane_boundary"]])
            lo = np.minimum(ln.left_z_m.min(), ln.right_z_m.min())
            hi = np.maximum(ln.left_z_m.max(), ln.right_z_m.max())
            assert len(ln.center_z_m) == len(ln.center_xy) and np.all((ln.center_z_m >= lo) & (ln.center_z_m <= hi))
        da = {str(r["id"]): r for r in data["drivable_areas"].values()}
        for p in back.map.drivable:
            z = [q["z"] for q in da[p.poly_id]["area_boundary"]]
            np.testing.assert_array_equal(p.z_m, z[:len(p.z_m)])
            assert len(p.z_m) == len(p.xy)
        assert all(len(c.z_m) == len(c.xy) for c in back.map.crosswalks)
        # the map spans metres of height on these logs (one height for all would float or sink the boxes)
        assert np.ptp(np.concatenate([ln.center_z_m for ln in back.map.lanes])) > 2.0
        # base_link (rear axle) is ~0.3 m above the road (docs/av2.md), so the box is lowered onto it
        h = ground_below_base_link_m(log.ego_xyz_m, log.map, log.ego)
        assert 0.2 < h < 0.45
        cube = _messages(path, "/markers/ego")[0][1].entities[0].cubes[0]
        assert cube.pose.position.z == pytest.approx(0.5 * log.ego.height_m - h)


# ------------------------------------------------------------------------------------------------ MCAP options


def _summary_groups(path: Path) -> tuple[set[int], int]:
    """(opcodes of the summary offset groups, data-section CRC)."""
    from mcap.records import DataEnd, SummaryOffset
    from mcap.stream_reader import StreamReader

    records = list(StreamReader(io.BytesIO(path.read_bytes())).records)
    groups = {r.group_opcode for r in records if isinstance(r, SummaryOffset)}
    crc = next(r.data_section_crc for r in records if isinstance(r, DataEnd))
    return groups, crc


def test_writers_set_data_crcs_and_skip_empty_index_groups(tmp_path):
    from mcap.opcode import Opcode

    from pipeline.log.write import ProtobufMcap

    write_log(make_straight_log(), tmp_path / "s.mcap")
    groups, crc = _summary_groups(tmp_path / "s.mcap")
    assert crc != 0 and Opcode.ATTACHMENT_INDEX not in groups and Opcode.METADATA_INDEX in groups
    assert Opcode.CHUNK_INDEX in groups
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    with open(tmp_path / "e.mcap", "wb") as f:
        w = ProtobufMcap(f)
        w.write("/x", SceneUpdate(), 5)
        w.finish()
    groups, crc = _summary_groups(tmp_path / "e.mcap")
    assert crc != 0 and not groups & {Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX}


# ------------------------------------------------------------------------------------------------ inspect export


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A log with a camera, through convert and mine, exported by ``inspect --format mcap``."""
    from pipeline.mining import MineConfig
    from pipeline.stages.convert import ConvertConfig, run_convert
    from pipeline.stages.inspect import InspectConfig, run_inspect
    from pipeline.stages.mine import run_mine
    from tests.test_mine import make_bank, make_log, shifted

    root = tmp_path_factory.mktemp("export")
    log = make_log("parked")
    write_log(log, root / "logs" / "parked.mcap")
    run_convert([root / "logs"], root / "shards", ConvertConfig())
    run_mine(root / "shards", make_bank(root / "bank", [shifted(0.3), shifted(-0.8), shifted(-1.5)]), root / "neg",
             MineConfig(perturb=False))
    out = run_inspect(root / "neg", root / "mcap", InspectConfig(format="mcap", max_scenes=2))
    return root, log, [Path(p) for p in out["files"]]


def test_inspect_export_connects_the_camera(exported):
    root, log, files = exported
    assert files
    assert read_log_camera(root / "logs" / "parked.mcap")[0] == "parked"
    for path in files:
        (_, calib), = _messages(path, "/cam_front/camera_info")
        assert (calib.width, calib.height) == (log.camera.width, log.camera.height)
        np.testing.assert_array_equal(np.array(calib.K).reshape(3, 3), log.camera.K)
        (t_static, tf), = _messages(path, "/tf_static")
        assert (tf.parent_frame_id, tf.child_frame_id) == ("base_link", "cam_front")
        np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z],
                                   log.camera.ego_from_cam[:3, 3])
        images = _messages(path, "/cam_front/image_rect_compressed")
        assert len(images) == 2 and all(img.frame_id == "cam_front" for _, img in images)
        assert t_static <= min(t for t, _ in images)
        groups, crc = _summary_groups(path)
        assert crc != 0
        from mcap.opcode import Opcode

        assert not groups & {Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX}


def test_inspect_export_tf_covers_annotations_and_images(exported):
    _, _, files = exported
    for path in files:
        tf_t = np.array([t for t, _ in _messages(path, "/tf")])
        ann_t = np.array([t for t, _ in _messages(path, "/markers/annotations")])
        img_t = np.array([t for t, _ in _messages(path, "/cam_front/image_rect_compressed")])
        assert np.all(np.diff(tf_t) > 0)
        # a pose at every annotation and camera time (not only "covering" them): Foxglove needs no extrapolation
        assert set(ann_t.tolist()) <= set(tf_t.tolist()) and set(img_t.tolist()) <= set(tf_t.tolist())
        (_, ego), = _messages(path, "/markers/ego")
        assert ego.entities[0].frame_id == "base_link" and ego.entities[0].frame_locked
        with open(path, "rb") as f:  # written in time order, like a layout-v1 log
            times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
        assert times == sorted(times) and times[0] == min(tf_t.min(), img_t.min())
        (_, da), = _messages(path, "/map/drivable_area")
        assert all(len(e.triangles) == 1 and len(e.triangles[0].indices) >= 3 for e in da.entities)


def test_inspect_export_extrapolates_the_ego_past_the_expert(exported):
    from pipeline.formats.negatives import NegativeTable
    from pipeline.render.inspection import scene_ego_poses
    from pipeline.stages.inspect import _Scenes

    root, _, _ = exported
    scenes = _Scenes(NegativeTable(root / "neg"))
    sc = scenes.get(scenes.ds.scene_ids[0])
    t, pose = scene_ego_poses(sc, sc.obs.t0_ns + 5_000_000_000)
    assert t[0] == sc.obs.t0_ns - 1_500_000_000 and t[-1] == sc.obs.t0_ns + 5_000_000_000
    np.testing.assert_allclose(pose[16:56], sc.expert_future_10hz, atol=1e-6)
    step = np.diff(pose[55:], axis=0)  # constant speed straight ahead (8 m/s east in this log)
    np.testing.assert_allclose(step, np.repeat(step[:1], len(step), axis=0), atol=1e-5)
    assert step[0, 0] == pytest.approx(0.8, abs=0.05)


# ------------------------------------------------------------------------------------------------ layout file


def test_foxglove_layout_names_only_written_topics():
    from pipeline.log.layout import TOPIC_SCHEMAS

    layout = json.loads((REPO / "docs" / "foxglove_layout.json").read_text())
    written = set(TOPIC_SCHEMAS) | {"/planning/expert", "/planning/negatives"}  # + the inspect export's
    panels = layout["configById"]
    assert set(panels["3D!dawam3d"]["topics"]) <= written
    assert "/markers/ego" in panels["3D!dawam3d"]["topics"]
    image = panels["Image!dawamcam"]["imageMode"]
    assert {image["imageTopic"], image["calibrationTopic"]} <= written
    assert panels["RawMessages!dawamcmd"]["topicPath"] in written
    from foxglove_schemas_protobuf.Odometry_pb2 import Odometry

    topic, *fields = panels["Plot!dawamspeed"]["paths"][0]["value"].split(".")
    assert topic == "/odom" and topic in written
    desc = Odometry.DESCRIPTOR
    for name in fields:  # the plotted path exists in the schema (the message path Foxglove resolves)
        fd = desc.fields_by_name[name]
        desc = fd.message_type
