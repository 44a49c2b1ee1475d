"""Trajectory sweep (issue 18 item 4): candidates around a plan, judged, the feasible ranked."""

from __future__ import annotations

import dataclasses
import math
import mmap
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from services.errors import InvalidParameters
from services.force import simulate
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex
from services.phantom import Phantom, PhantomSpec, make_phantom
from services.recognizer import RecognizerSettings
from services.scan import volume_to_cloud
from services.sweep import (
    IndexFiles,
    SimulationOptions,
    SweepCandidate,
    candidate_paths,
    chunk_sizes,
    evaluate_path,
    load_index_files,
    locality_order,
    rank_candidates,
    sweep,
    write_index_files,
)

# a faster feed keeps the noise-free recognizer's sample count (and the test) small
OPTIONS = SimulationOptions(
    drill=Drill(feed_mm_s=2.0), recognizer=RecognizerSettings(feed_mm_s=2.0, stop_at=4)
)


@pytest.fixture(scope="module")
def plate() -> Phantom:
    """An 8 x 8 mm plate at 0.1 mm voxels, tilted 12 deg: oblique paths cross more cortex."""
    return make_phantom(PhantomSpec(voxel_mm=0.1, tilt_deg=12.0, seed=3))


@pytest.fixture(scope="module")
def plate_index(plate: Phantom) -> CloudIndex:
    return CloudIndex(volume_to_cloud(plate.volume))


def _vertical_plan(ph: Phantom) -> ScrewPath:
    """A path along z through the plate's centre (not along its tilted normal)."""
    c = np.asarray(ph.truth.centre_mm)
    return ScrewPath((c[0], c[1], c[2] - 1.2), (c[0], c[1], c[2] + ph.spec.total_mm + 2.5))


def test_candidates_are_deterministic_and_fill_the_disk_and_the_cone():
    path = ScrewPath((1.0, 2.0, 3.0), (4.0, 6.0, 15.0))
    a = candidate_paths(path, surface_depth_mm=1.5, radius_mm=2.0, cone_deg=10.0, n_candidates=400)
    b = candidate_paths(path, surface_depth_mm=1.5, radius_mm=2.0, cone_deg=10.0, n_candidates=400)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    entries, targets, offsets, tilts = a
    np.testing.assert_array_equal(entries[0], path.entry)
    np.testing.assert_array_equal(targets[0], path.target)
    axes = targets - entries
    lengths = np.linalg.norm(axes, axis=1)
    np.testing.assert_allclose(lengths, path.length_mm, rtol=1e-12)
    axes /= lengths[:, None]
    # the tilt reported is the angle to the plan's axis, at most the cone
    angle = np.degrees(np.arccos(np.clip(axes @ path.axis, -1, 1)))
    np.testing.assert_allclose(angle, tilts[:, 0], atol=1e-6)
    assert tilts[:, 0].max() <= 10.0 + 1e-9
    assert tilts[:, 0].max() > 9.0  # the cone is used to its edge
    # each line passes through S0 + offset (in the plan's perpendicular plane) at depth B1
    r = np.hypot(offsets[:, 0], offsets[:, 1])
    assert r.max() <= 2.0 + 1e-9
    assert r.max() > 1.9
    # uniform on the disk: about a quarter of the points within half the radius
    assert 0.2 < np.mean(r < 1.0) < 0.3
    s0 = path.point_at(1.5)
    through = entries + 1.5 * axes
    d = through - s0
    np.testing.assert_allclose(d @ path.axis, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), r, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"radius_mm": -1.0}, "radius_mm"),
        ({"radius_mm": 25.0}, "radius_mm"),
        ({"cone_deg": math.nan}, "cone_deg"),
        ({"cone_deg": 60.0}, "cone_deg"),
        ({"n_candidates": 0}, "n_candidates"),
        ({"n_candidates": 2.5}, "n_candidates"),
    ],
)
def test_bad_sweep_parameters_are_refused_by_name(kwargs, word):
    args = {"radius_mm": 2.0, "cone_deg": 10.0, "n_candidates": 10} | kwargs
    with pytest.raises(InvalidParameters, match=word):
        candidate_paths(ScrewPath((0, 0, 0), (0, 0, 10)), surface_depth_mm=1.0, **args)


def _plate_sweep(plate, plate_index, **kw):
    """The 24-candidate sweep around the plate's vertical plan (``kw``: e.g. ``chunk_size``)."""
    return sweep(
        plate_index,
        _vertical_plan(plate),
        options=OPTIONS,
        radius_mm=1.5,
        cone_deg=20.0,
        n_candidates=24,
        **kw,
    )


@pytest.fixture(scope="module")
def plate_sweep(plate, plate_index):
    return _plate_sweep(plate, plate_index)


def test_each_candidate_reports_the_true_cortical_purchase(plate, plate_sweep):
    """Truth: the phantom's surfaces along each candidate; each cortex within the paper's 0.3 mm."""
    res = plate_sweep
    assert len(res.candidates) == 24
    assert [c.number for c in res.candidates] == list(range(24))
    for c in res.candidates:
        path = ScrewPath(c.entry_mm, c.target_mm)
        truth = plate.truth.boundary_depths(path)
        h1, h2 = truth["B2"] - truth["B1"], truth["B4"] - truth["B3"]
        assert c.h_p1_mm == pytest.approx(h1, abs=0.3)
        assert c.h_p2_mm == pytest.approx(h2, abs=0.3)
        assert c.cortical_purchase_mm == pytest.approx(c.h_p1_mm + c.h_p2_mm)
        assert c.surface_entry_mm is not None
        depth_b1 = float(np.dot(np.subtract(c.surface_entry_mm, path.entry), path.axis))
        assert depth_b1 == pytest.approx(truth["B1"], abs=0.3)
    # the tilt changes the purchase: 3 mm of cortex along the normal, 3 / cos(angle) along a path
    purchases = [c.cortical_purchase_mm for c in res.candidates]
    assert max(purchases) - min(purchases) > 0.1


def test_feasible_candidates_carry_margins_and_a_stop_before_the_far_surface(plate, plate_sweep):
    res = plate_sweep
    feasible = [c for c in res.candidates if c.stop_feasible]
    assert len(feasible) == res.n_feasible >= 20  # a clean plate: (nearly) every path works
    for c in feasible:
        assert c.reasons == ()
        truth = plate.truth.boundary_depths(ScrewPath(c.entry_mm, c.target_mm))
        # stop at the second cortex (stop_at 4): between B3 and B4, at least 0.5 mm before B4
        assert c.stop_depth_mm is not None
        assert c.margin_to_far_surface_mm is not None
        assert truth["B3"] - 0.3 < c.stop_depth_mm < truth["B4"] - 0.5 + 0.3
        assert c.margin_to_far_surface_mm >= 0.5
        for m in (c.margin_th1_n, c.margin_th2_n, c.margin_th3_n, c.margin_th4_n):
            assert m is not None
            assert m > 0.3
    assert all(not c.stop_feasible for c in res.candidates if c.number not in set(res.ranking))


def test_ranking_puts_the_most_cortical_purchase_first(plate_sweep):
    res = plate_sweep
    ranked = [res.candidates[k] for k in res.ranking]
    assert res.best is ranked[0]
    bins = [math.floor(c.cortical_purchase_mm / 0.1 + 1e-9) for c in ranked]
    assert bins == sorted(bins, reverse=True)
    # the plate's normal is tilted 12 deg from the plan: the best path is more oblique than
    # the plan, so it crosses more cortex than the plan (candidate 0)
    assert res.best.cortical_purchase_mm > res.candidates[0].cortical_purchase_mm + 0.05


def _cand(number: int, **kw) -> SweepCandidate:
    base = {
        "number": number,
        "entry_mm": (0.0, 0.0, 0.0),
        "target_mm": (0.0, 0.0, 10.0),
        "offset_mm": (0.0, 0.0),
        "tilt_deg": 0.0,
        "tilt_azimuth_deg": 0.0,
        "surface_entry_mm": (0.0, 0.0, 1.0),
        "stop_feasible": True,
        "reasons": (),
        "h_p1_mm": 1.5,
        "h_p2_mm": 1.5,
        "cortical_purchase_mm": 3.0,
        "margin_th1_n": 2.0,
        "margin_th2_n": 2.0,
        "margin_th3_n": 2.0,
        "margin_th4_n": 2.0,
        "predicted_switch_mm": {},
        "stop_depth_mm": 7.0,
        "margin_to_far_surface_mm": 1.0,
    }
    return SweepCandidate(**(base | kw))


def test_ranking_rule_table():
    cands = [
        _cand(0),
        _cand(1, cortical_purchase_mm=3.5),  # more purchase wins
        _cand(2, cortical_purchase_mm=3.5, margin_th3_n=1.0),  # then the smallest margin
        _cand(3, stop_feasible=False, cortical_purchase_mm=9.0, reasons=("x",)),  # never ranked
        _cand(4, margin_to_far_surface_mm=1.5),  # then the margin to the far surface
        _cand(5, offset_mm=(0.5, 0.0)),  # then the closer to the plan
        _cand(6, cortical_purchase_mm=3.04),  # same 0.1 mm bin as 3.0: closeness decides
    ]
    order = rank_candidates(cands, stop_at=4, radius_mm=2.0, cone_deg=10.0)
    assert order == (1, 2, 4, 0, 6, 5)
    # a stop at the exit ignores the margin to the far surface (it is drilled through)
    order5 = rank_candidates(cands, stop_at=5, radius_mm=2.0, cone_deg=10.0)
    assert order5 == (1, 2, 0, 4, 6, 5)
    # for a stop at cancellous bone, the second cortex's thresholds do not matter
    cands3 = [_cand(0, margin_th3_n=0.1), _cand(1, margin_th3_n=5.0, offset_mm=(1.0, 0.0))]
    assert rank_candidates(cands3, stop_at=3, radius_mm=2.0, cone_deg=10.0) == (0, 1)


def test_candidates_off_the_bone_are_refused_with_the_reason():
    """An 8 mm plate, entries up to 7 mm from its centre with no tilt: the far ones miss it."""
    ph = make_phantom(PhantomSpec(voxel_mm=0.1, seed=1))
    index = CloudIndex(volume_to_cloud(ph.volume))
    res = sweep(
        index, ph.default_path(), options=OPTIONS, radius_mm=7.0, cone_deg=0.0, n_candidates=16
    )
    inside = [c for c in res.candidates if max(map(abs, c.offset_mm)) <= 4.0 - 1.5 - 0.2]
    outside = [c for c in res.candidates if max(map(abs, c.offset_mm)) >= 4.0 + 1.5 + 0.2]
    assert len(inside) >= 2
    assert len(outside) >= 3
    assert all(c.stop_feasible for c in inside)
    for c in outside:
        assert not c.stop_feasible
        assert c.cortical_purchase_mm is None
        assert c.stop_depth_mm is None
        assert any("does not meet bone" in r for r in c.reasons), c.reasons
    assert set(res.ranking) == {c.number for c in res.candidates if c.stop_feasible}


def test_no_automatic_stop_means_nothing_is_feasible(plate, plate_index):
    opts = dataclasses.replace(OPTIONS, recognizer=RecognizerSettings(feed_mm_s=2.0, stop_at=None))
    res = sweep(plate_index, _vertical_plan(plate), options=opts, n_candidates=3)
    assert res.ranking == ()
    assert res.best is None
    assert all(any("by hand" in r for r in c.reasons) for c in res.candidates)
    assert any("No candidate" in w for w in res.warnings)


def test_path_missing_the_bone_warns_and_places_candidates_at_its_entry(plate_index):
    path = ScrewPath((50.0, 50.0, 0.0), (50.0, 50.0, 10.0))
    res = sweep(plate_index, path, options=OPTIONS, radius_mm=1.0, n_candidates=4)
    assert res.surface_point_mm == pytest.approx(path.entry_mm)
    assert any("does not meet bone" in w for w in res.warnings)
    assert res.ranking == ()


def _crossings(
    entries: np.ndarray, targets: np.ndarray, path: ScrewPath, depths: tuple[float, ...]
) -> np.ndarray:
    """Where each line crosses the planes perpendicular to the plan at ``depths`` (mm)."""
    from services.geometry import orthonormal_frame

    e1, e2, u = orthonormal_frame(path.axis)
    axes = targets - entries
    cols = []
    for s in depths:
        t = (s - (entries - path.entry) @ u) / (axes @ u)
        p = entries + t[:, None] * axes - path.entry
        cols += [p @ e1, p @ e2]
    return np.column_stack(cols)


def test_locality_order_puts_neighbouring_lines_one_after_another():
    path = ScrewPath((1.0, 2.0, 3.0), (4.0, 6.0, 15.0))
    entries, targets, _, _ = candidate_paths(
        path, surface_depth_mm=1.5, radius_mm=2.0, cone_deg=10.0, n_candidates=1000
    )
    order = locality_order(entries, targets, path, surface_depth_mm=1.5)
    assert sorted(order.tolist()) == list(range(1000))
    c = _crossings(entries, targets, path, (1.5, path.length_mm))
    step_halton = np.linalg.norm(np.diff(c, axis=0), axis=1)
    step_ordered = np.linalg.norm(np.diff(c[order], axis=0), axis=1)
    # the Halton sequence jumps across the disk and the cone (3.4 mm between consecutive
    # lines on average); the Z-order walks through neighbours (1.0 mm)
    assert step_ordered.mean() < 0.35 * step_halton.mean()
    # a chunk of 50 consecutive lines stays within part of the search space (3.5 of 7.5 mm)
    spread = [np.ptp(c[order[i : i + 50]], axis=0).max() for i in range(0, 1000, 50)]
    assert np.median(spread) < 0.6 * np.ptp(c, axis=0).max()


@pytest.mark.parametrize(("n", "size"), [(1000, 50), (12, 2), (7, 50), (1, 1), (200, 1)])
def test_chunk_sizes_cover_every_candidate_and_shrink_towards_the_end(n, size):
    sizes = chunk_sizes(n, size)
    assert sum(sizes) == n
    assert max(sizes) <= size
    assert min(sizes) >= 1
    assert sizes == sorted(sizes, reverse=True)
    if n >= 16 * size:  # a long sweep ends with chunks of an eighth of the full size
        assert sizes[0] == size
        assert sizes[-2] == -(-size // 8)


def test_every_chunking_gives_the_same_sweep_and_each_candidate_equals_its_own_plan(
    plate, plate_index, plate_sweep
):
    """The sweep's best is offered as a new plan: the figures of a candidate evaluated in a
    chunk with its neighbours must be exactly those of its path simulated alone."""
    for chunk in (1, 5, 24):
        again = _plate_sweep(plate, plate_index, chunk_size=chunk)
        assert again == plate_sweep
    res = plate_sweep
    picks = {res.ranking[0], res.ranking[-1], 0, 23}
    for k in sorted(picks):
        c = res.candidates[k]
        path = ScrewPath(c.entry_mm, c.target_mm)
        alone = sweep(
            plate_index, path, options=OPTIONS, radius_mm=0.0, cone_deg=0.0, n_candidates=1
        ).candidates[0]
        mine = dataclasses.asdict(c) | {"number": 0, "offset_mm": (0.0, 0.0)}
        mine |= {"tilt_deg": 0.0, "tilt_azimuth_deg": 0.0}
        assert dataclasses.asdict(alone) == mine
        # and the plan's own simulation, array for array
        result, predicted = evaluate_path(plate_index, path, OPTIONS)
        assert predicted == c.predicted_switch_mm
        assert result.key.h_p1 == c.h_p1_mm
        assert result.key.h_p2 == c.h_p2_mm


def _backed_by_file(a: object) -> bool:
    """Whether an array's memory is a memory-mapped file (a view of one, not a copy)."""
    while a is not None:
        if isinstance(a, np.memmap | mmap.mmap):
            return True
        a = getattr(a, "base", None)
    return False


def test_index_files_are_memory_mapped_and_simulate_the_same(tmp_path, plate, plate_index):
    files = write_index_files(plate_index, tmp_path / "idx")
    assert write_index_files(plate_index, tmp_path / "idx") == files  # kept, not rewritten
    loaded = load_index_files(files)
    assert _backed_by_file(loaded.points_mm)
    assert _backed_by_file(loaded.weights)
    # the grid's origin is a small array in memory (writable, as in a built index): numba's
    # kernels need no variant of their own for a mapped index's ``lo_mm``
    assert not _backed_by_file(loaded.lo_mm)
    assert loaded.lo_mm.flags.writeable
    np.testing.assert_array_equal(loaded.lo_mm, plate_index.lo_mm)
    assert load_index_files(IndexFiles(str(tmp_path / "idx"))) is loaded  # opened once
    path = _vertical_plan(plate)
    a, b = simulate(plate_index, path), simulate(loaded, path)
    np.testing.assert_array_equal(a.force_n, b.force_n)
    assert a.boundaries == b.boundaries
    with pytest.raises(InvalidParameters, match="no saved cloud index"):
        load_index_files(IndexFiles(str(tmp_path / "missing")))


def _small_sweep(source, plate, *, executor=None, chunk_size=50):
    return sweep(
        source,
        _vertical_plan(plate),
        options=OPTIONS,
        radius_mm=1.5,
        cone_deg=20.0,
        n_candidates=8,
        executor=executor,
        chunk_size=chunk_size,
    )


@pytest.mark.slow
def test_process_pool_gives_the_same_sweep(tmp_path, plate, plate_index):
    files = write_index_files(plate_index, tmp_path / "idx")
    local = _small_sweep(plate_index, plate)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        pooled = _small_sweep(files, plate, executor=pool, chunk_size=3)
    assert pooled == local


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_sweep(tmp_path, plate, plate_index):
    distributed = pytest.importorskip("distributed")
    files = write_index_files(plate_index, tmp_path / "idx")
    local = _small_sweep(plate_index, plate)
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        on_dask = _small_sweep(files, plate, executor=client.get_executor())
        assert len(client.scheduler_info()["workers"]) == 2
    assert on_dask == local


# -- on the shared clinical CT (skipped without the shared data folder) ---------------------


@pytest.fixture(scope="module")
def ct_index() -> CloudIndex:
    from services.scan import load_scan
    from tests.conftest import shared_data

    return CloudIndex(volume_to_cloud(load_scan(shared_data("bonelab_clinicalCT_lowerleg"))))


def test_clinical_ct_sweep_best_candidate_works_as_a_plan(ct_index):
    """A medio-lateral plan across the left tibia (0.84 x 0.84 x 3 mm voxels): the best
    feasible candidate, simulated again as a plan of its own, is feasible with the same
    numbers, and its stop lands in its second cortex."""
    plan = ScrewPath((-150.0, 74.0, -1381.9), (-100.0, 74.0, -1381.9))
    res = sweep(ct_index, plan, options=OPTIONS, radius_mm=3.0, cone_deg=10.0, n_candidates=40)
    assert res.candidates[0].stop_feasible, res.candidates[0].reasons
    assert res.n_feasible >= 20  # the shaft is wide: most paths within 3 mm / 10 deg work
    for c in res.candidates:
        assert c.stop_feasible == (c.reasons == ())
    best = res.best
    assert best is not None
    assert best.cortical_purchase_mm >= res.candidates[0].cortical_purchase_mm
    again = sweep(
        ct_index,
        ScrewPath(best.entry_mm, best.target_mm),
        options=OPTIONS,
        radius_mm=0.0,
        cone_deg=0.0,
        n_candidates=1,
    ).candidates[0]
    assert again.stop_feasible
    assert again.cortical_purchase_mm == pytest.approx(best.cortical_purchase_mm, abs=1e-9)
    assert again.stop_depth_mm == pytest.approx(best.stop_depth_mm, abs=1e-9)
    r = simulate(ct_index, ScrewPath(best.entry_mm, best.target_mm), drill=OPTIONS.drill)
    assert r.boundaries.B3 < best.stop_depth_mm < r.boundaries.B4
