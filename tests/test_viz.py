"""The recording, read back through rerun's own API: blueprint, entities and their types,
one replayed estimate per keyframe, coordinates small enough for float32."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from bathyslam.loops import LoopRecord
from bathyslam.mapping import consistency, map_grids
from bathyslam.pcss.similarity import Similarity
from bathyslam.registration import Verification
from bathyslam.viz import Scene, write_recording

FAR = np.array([4.5e5, 6.2e6, 0.0])  # UTM-sized coordinates: float32 keeps metres only


def _scene(n_kf: int = 20, window: int = 8) -> Scene:
    rng = np.random.default_rng(0)
    pings = 400
    t = 1000.0 + 0.5 * np.arange(pings)
    track = FAR + np.column_stack([np.linspace(0, 400, pings), 30 * np.sin(np.arange(pings) / 40),
                                   np.zeros(pings)])
    per = 30
    before = np.repeat(track, per, axis=0) + rng.normal(0, [10, 10, 0.3], (pings * per, 3))
    before[:, 2] -= 50.0
    after = before + [0.5, -0.2, 0.0]
    offsets = np.arange(pings + 1) * per
    kf_pings = np.linspace(10, pings - 10, n_kf).astype(int)
    dr = np.repeat(np.eye(4)[None], n_kf, axis=0)
    dr[:, :3, 3] = track[kf_pings]
    final = dr.copy()
    final[:, 0, 3] += 0.5
    estimates = []
    for stop in range(window, n_kf + window, window):
        stop = min(stop, n_kf)
        est = dr[:stop].copy()
        est[:, 1, 3] += 0.01 * stop  # each window moves the estimate
        estimates.append((stop, est.astype(np.float32)))
    crops = [before[offsets[p - 5]:offsets[p + 5]] for p in kf_pings]

    def record(q, m, verdict):
        v = None if verdict == "not verified" else Verification(
            accepted=verdict in ("accepted", "dropped"), reason=verdict, T=np.eye(4),
            covariance=np.eye(6), overlap=0.8, fitness=0.7, rmse_m=0.1, correction_m=0.3,
            degenerate=0, seconds=0.01)
        return LoopRecord(query=q, match=m, query_ping=int(kf_pings[q]),
                          match_ping=int(kf_pings[m]),
                          similarity=Similarity(gamma=3.5, S=np.full(6, 0.6)), distance_m=5.0,
                          dr_distance_m=5.0, gate_m=60.0, verdict=verdict, reason=verdict,
                          verification=v, weight=1.0 if v is not None and v.accepted else None)

    loops = [record(12, 2, "accepted"), record(15, 3, "rejected"), record(18, 1, "not verified"),
             record(19, 4, "dropped")]
    lines = (np.arange(pings) // 100) % 2
    grids = map_grids(before, after, consistency(before, lines, offsets, 5.0),
                      consistency(after, lines, offsets, 5.0))
    return Scene(before=before, after=after, ping_offsets=offsets, ping_time_s=t,
                 trajectories={"dr": track, "optimised": track + [0.5, 0, 0], "truth": track},
                 keyframe_pings=kf_pings, keyframe_dr=dr, keyframe_final=final,
                 keyframe_crops=crops, estimates=tuple(estimates), loops=loops, grids=grids,
                 crs="EPSG:32631", survey_origin_m=(0.0, 0.0))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("viz") / "recording.rrd"
    scene = _scene()
    write_recording(path, scene, max_points=5000, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from rerun.chunk import RrdReader
    return scene, RrdReader(path)


def _archetypes(reader) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for column in reader.store().schema().component_columns():
        out.setdefault(column.entity_path, set()).add(column.archetype.split(".")[-1])
    return out


def test_the_blueprint_is_saved_in_the_recording(recording):
    _, reader = recording
    assert [b.kind for b in reader.blueprints()] == ["blueprint"]


def test_every_entity_is_there_with_its_type(recording):
    scene, reader = recording
    types = _archetypes(reader)
    expected = {"/before/map": "Points3D", "/after/map": "Points3D",
                "/before/trajectory/dr": "LineStrips3D",
                "/after/trajectory/optimised": "LineStrips3D",
                "/after/trajectory/truth": "LineStrips3D", "/after/loops/accepted": "LineStrips3D",
                "/after/loops/rejected": "LineStrips3D", "/after/loops/dropped": "LineStrips3D",
                "/after/loops/not_verified": "LineStrips3D", "/replay/trajectory": "LineStrips3D",
                "/replay/loops": "LineStrips3D", "/loops/table": "TextDocument",
                "/info/origin": "TextDocument", "/plots/gamma": "Scalars",
                "/plots/icp_fitness": "Scalars", "/loops/crops/match": "Points3D",
                "/loops/crops/query_before": "Points3D", "/loops/crops/query_after": "Points3D",
                **{f"/grids/{g}": "EncodedImage" for g in ("depth_before", "depth_after",
                                                           "consistency_before",
                                                           "consistency_after",
                                                           "depth_difference")}}
    for entity, archetype in expected.items():
        assert archetype in types.get(entity, set()), entity
    for k in range(len(scene.keyframe_pings)):  # each keyframe's tile, placed by a transform
        assert {"Points3D", "Transform3D"} <= types[f"/replay/map/kf{k:05d}"]


def _rows(reader, entity: str, timeline: str) -> int:
    return sum(c.num_rows for c in reader.store().stream()
               if c.entity_path == entity and timeline in c.timeline_names)


def test_the_replay_has_one_estimate_per_keyframe_and_the_final_one(recording):
    scene, reader = recording
    assert _rows(reader, "/replay/trajectory", "ping_time") == len(scene.keyframe_pings) + 1
    # only loops that reached registration have an ICP fitness (no fitness-0 points)
    assert _rows(reader, "/plots/icp_fitness", "ping_time") == 3
    assert _rows(reader, "/plots/gamma", "ping_time") == 4


def test_no_logged_position_is_far_from_the_origin(recording):
    _, reader = recording
    checked = 0
    for chunk in reader.store().stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith((":positions", ":strips", ":translation")):
                values = batch.column(name)
                while hasattr(values, "flatten"):
                    values = values.flatten()
                xyz = np.asarray(values, dtype=np.float64)
                if len(xyz):
                    assert np.abs(xyz).max() < 1e5, (chunk.entity_path, name)
                    checked += 1
    assert checked > 20


def test_maps_are_sampled_per_tile_so_sparse_parts_keep_their_points():
    from bathyslam.viz import _sample_tiles

    dense, sparse = np.zeros((100_000, 3)), np.ones((300, 3))
    points = np.vstack([dense, sparse])
    tiles = _sample_tiles(points, np.array([0, 100_000, 100_300]), 1_000, seed=0)
    assert [len(t) for t in tiles] == [500, 300]  # a global sample would keep ~3 sparse points
    assert (tiles[1] == 1).all()


def test_a_replay_without_closed_loops_has_empty_loop_rows(tmp_path):
    """Every replayed state still has a row of loops (none), so scrubbing shows no stale ones."""
    from dataclasses import replace

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from rerun.chunk import RrdReader
    scene = _scene()
    scene = replace(scene, loops=[r for r in scene.loops
                                  if r.verdict not in ("accepted", "dropped")])
    write_recording(tmp_path / "r.rrd", scene, max_points=5000, seed=1)
    reader = RrdReader(tmp_path / "r.rrd")
    assert _rows(reader, "/replay/loops", "ping_time") == len(scene.keyframe_pings) + 1
    strips = [s for c in reader.store().stream() if c.entity_path == "/replay/loops"
              and "ping_time" in c.timeline_names
              for s in c.to_record_batch().column("LineStrips3D:strips").to_pylist()]
    assert strips and all(s == [] for s in strips)
