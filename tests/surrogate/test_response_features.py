"""Response features: the actuated response joins the design scalars only when asked for, and never silently."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import surrogate.parallel as parallel
from fem.grasp.objects import approach_height, make_object, pose_transform
from surrogate.contact import (
    CLEARANCE_MM,
    COIN_THICKNESS_MM,
    CONTACT_FEATURES,
    CONTACT_STIFFNESS,
    FACING_TOL,
    MARGIN_MM,
    TRAVEL_FRACTION,
    grasp_contact_features,
)
from surrogate.dataset import build_dataset
from surrogate.errors import SurrogateError
from surrogate.features import DESIGN_SCALARS, FeatureSpec
from surrogate.registry import Registry
from surrogate.response import RESPONSE_FILE, RESPONSE_SCALARS, RESPONSE_VERSION, SURFACE_FILE, ActuatedSurface
from surrogate.workflow import predict_designs, retrain


def _plane(z_mm: float = 10.0, sink_mm: float = 0.0, half_mm: float = 30.0) -> ActuatedSurface:
    """A flat face at height ``z_mm`` (1 mm^2 nodes on a 1 mm grid) that the vacuum moves down by ``sink_mm``."""
    g = np.arange(-half_mm, half_mm + 0.5, 1.0)
    x, y = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, z_mm)], axis=1)
    disp = np.tile([0.0, 0.0, -sink_mm], (x.size, 1))
    return ActuatedSurface(pts, disp, np.ones(x.size), np.full(x.size, 0.3), np.zeros(2), 1.0)


def _write_response(run_dir, k: int) -> None:
    (run_dir / RESPONSE_FILE).write_text(json.dumps({
        "version": RESPONSE_VERSION, "vacuum_set_kPa": -74.0, "leak_ratio": 1e-4 * k,
        "vacuum_at_gripper_kPa": -74.0 + k, "stroke_per_kPa_mm": 0.1 * (k + 1), "collapsed_stroke_mm": 2.0 + k}))
    face = _plane(sink_mm=0.1 * k)
    np.savez(run_dir / SURFACE_FILE, points_mm=face.points, displacement_mm=face.displacement, area_mm2=face.area,
             compliance_mm_per_N=face.compliance, axis_mm=face.axis, step_mm=np.array(face.step))


@pytest.fixture
def responded(tmp_path, archive):
    """A copy of the synthetic archive with a response.json in every run folder (values from the design's rank)."""
    designs = tmp_path / "designs"
    shutil.copytree(archive.designs, designs)
    for k, d in enumerate(archive.ids):
        _write_response(designs / d, k)
    return designs


def test_the_spec_round_trips_and_old_specs_read_as_without_response():
    spec = FeatureSpec(("a", "b"), response=True)
    assert FeatureSpec.from_dict(spec.to_dict()) == spec
    assert spec.design_scalar_names == DESIGN_SCALARS + RESPONSE_SCALARS
    assert set(RESPONSE_SCALARS) <= set(spec.scalar_names)
    plain = FeatureSpec(("a", "b"))
    assert "response" not in plain.to_dict()  # earlier models' specs and data fingerprints are unchanged
    assert FeatureSpec.from_dict(plain.to_dict()).response is False
    with pytest.raises(SurrogateError, match="response must be true or false"):
        FeatureSpec(("a",), response="yes")


def test_contact_features_of_a_sphere_under_a_flat_face_match_the_closed_form():
    # the sphere (R = 18.5) rises until its top is 0.5 mm below the face at z = 10: centre at z = -9
    sink = 1.0
    f = dict(zip(CONTACT_FEATURES, grasp_contact_features(_plane(sink_mm=sink), "sphere", (0.0, 0.0, 0.0, 0.0)),
                 strict=True))
    pts = _plane().points
    phi_x = np.linalg.norm(pts - [0.0, 0.0, -9.0], axis=1) - 18.5
    phi_y = np.linalg.norm(pts - [0.0, 0.0, -9.0 + sink], axis=1) - 18.5
    near = phi_x < MARGIN_MM
    assert f["approach_shortfall_mm"] == pytest.approx(0.0, abs=1e-6)
    assert f["near_nodes"] == near.sum() == np.sum(np.hypot(pts[:, 0], pts[:, 1]) ** 2 < 20.0**2 - 19.0**2)
    assert f["actuated_min_gap_mm"] == pytest.approx(0.5 - sink, abs=1e-6)
    assert f["interference_mm3"] == pytest.approx(np.maximum(0.0, MARGIN_MM - phi_y).sum(), rel=1e-6)
    assert f["closing_mm3"] == pytest.approx((phi_x - phi_y)[near].sum(), rel=1e-6)
    # each node a spring of 0.3 mm/N in series with the penalty 5 N/mm^3 x 1 mm^2: f = p / (0.3 + 0.2)
    assert f["normal_force_N"] == pytest.approx(np.maximum(0.0, MARGIN_MM - phi_y).sum() / 0.5, rel=1e-6)
    assert f["median_compliance_mm_per_N"] == pytest.approx(0.3)
    # the face is above the sphere: it presses the object out of the gripper, blocks no pull-out, and lets go
    assert f["top_interference_mm3"] == pytest.approx(f["interference_mm3"])
    assert f["pullout25_blocking_mm3"] == 0.0 and f["pullout100_interference_mm3"] == 0.0
    assert f["blocking_force_N"] == 0.0 and f["pullout50_force_N"] == 0.0
    # a face that rises away from the object touches nothing; an offset beyond the face's reach neither
    away = dict(zip(CONTACT_FEATURES, grasp_contact_features(_plane(sink_mm=-3.0), "sphere", (0, 0, 0, 0)),
                    strict=True))
    assert away["interference_mm3"] == 0.0 and away["actuated_min_gap_mm"] == pytest.approx(3.5, abs=1e-6)
    small = _plane(half_mm=4.0)
    off = dict(zip(CONTACT_FEATURES, grasp_contact_features(small, "cube", (40.0, 0.0, 0.0, 0.0)), strict=True))
    assert off["near_nodes"] == 0 and off["interference_mm3"] == 0.0


def _every_node_contact_features(surface: ActuatedSurface, name: str, pose) -> np.ndarray:
    """The features by their definitions (surrogate.contact's table), every node evaluated at every placement."""
    obj = make_object(name, COIN_THICKNESS_MM)
    x, a, c = surface.points, surface.area, surface.compliance
    y = x + surface.displacement
    h0 = approach_height(obj, x, surface.axis, np.eye(3), np.array([0.0, 0.0, 1.0]), CLEARANCE_MM, 0.5 * surface.step)
    offset, rot, lift = pose_transform(*pose)
    xy = surface.axis + offset[:2]
    h = approach_height(obj, x, xy, rot, lift, CLEARANCE_MM, 0.5 * surface.step, cap=h0)
    centre = np.array([xy[0], xy[1], h])
    phi_x, _ = obj.signed_distance(x, centre, rot)
    phi_y, n = obj.signed_distance(y, centre, rot)
    near, pen, along = phi_x < MARGIN_MM, np.maximum(0.0, MARGIN_MM - phi_y), n @ lift
    lateral = np.abs(n - along[:, None] * lift).sum(axis=1)
    spring = 1.0 / (c + 1.0 / (CONTACT_STIFFNESS * a))
    out = [h0 - h, near.sum(), a[near].sum(), phi_y.min(), (a * pen).sum(), (a * pen * lateral).sum(),
           (a * pen)[along > FACING_TOL].sum(), ((phi_x - phi_y) * a)[near].sum(), a[phi_y < MARGIN_MM].sum()]
    forces = []
    for f in (25, 50, 100):
        phi_d, n_d = obj.signed_distance(y, centre - f / 100 * TRAVEL_FRACTION * obj.height_mm * lift, rot)
        pen_d, blocking = np.maximum(0.0, MARGIN_MM - phi_d), n_d @ lift < -FACING_TOL
        out += [(a * pen_d).sum(), (a * pen_d)[blocking].sum(), (pen_d > 0).sum()]
        forces += [(spring * pen_d).sum(), (spring * pen_d)[blocking].sum()]
    force = spring * pen
    out += [force.sum(), force[along < -FACING_TOL].sum(), (force * np.sqrt(np.maximum(0.0, 1 - along**2))).sum(),
            np.median(c), *forces[:4]]
    return np.asarray(out, dtype=float)


def test_contact_features_equal_their_definitions_over_every_node(tmp_path):
    # the bounding-sphere prefilters, the one signed-distance call and the shortcuts change nothing
    from surrogate.response import read_surface
    from surrogate.synthetic import write_synthetic_archive, write_synthetic_responses

    ids = write_synthetic_archive(tmp_path, 2, seed=3)
    write_synthetic_responses([tmp_path / i for i in ids], seed=3)
    rng = np.random.default_rng(0)
    poses = [(0.0, 0.0, 0.0, 0.0), *((*rng.uniform(-8, 8, 2), *rng.uniform(-15, 15, 2)) for _ in range(3))]
    touching = 0
    for surface in (read_surface(tmp_path / ids[0]), read_surface(tmp_path / ids[1]), _plane(sink_mm=1.0)):
        for name in ("sphere", "cube", "coin"):
            for pose in poses:
                want = _every_node_contact_features(surface, name, pose)
                got = grasp_contact_features(surface, name, pose)
                np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=f"{name} at {pose}")
                touching += want[CONTACT_FEATURES.index("interference_mm3")] > 0
    assert touching >= 24  # of 36 grasps: the comparison covers contact, not only empty sums


def test_the_dataset_carries_the_response_columns(responded, archive):
    ds = build_dataset([archive.logs_r1], responded, response=True)
    assert ds.spec.response
    names = list(ds.spec.scalar_names)
    k = np.asarray([archive.ids.index(d) for d in ds.design_ids])
    np.testing.assert_allclose(ds.design_scalars[:, names.index("leak_ratio")], 1e-4 * k)
    np.testing.assert_allclose(ds.design_scalars[:, names.index("vacuum_magnitude_kPa")], 74.0 - k)
    np.testing.assert_allclose(ds.design_scalars[:, names.index("log10_collapsed_stroke_mm")], np.log10(2.0 + k))
    # contact features per row: the faces sink by 0.1 k mm, so the interference grows with the design's rank
    col = list(ds.spec.scene_names).index("interference_mm3")
    centre = ds.centre_mask() & (ds.rows["object"] == "sphere")
    by_rank = {int(k[ds.design_index[i]]): ds.scene[i, col] for i in np.nonzero(centre)[0]}
    ranks = sorted(by_rank)
    assert np.all(np.diff([by_rank[r] for r in ranks]) > 0)
    plain = build_dataset([archive.logs_r1], responded)
    assert not plain.spec.response and plain.design_scalars.shape[1] == ds.design_scalars.shape[1] - 4
    assert plain.scene.shape[1] == ds.scene.shape[1] - len(CONTACT_FEATURES)
    assert plain.fingerprint != ds.fingerprint


@pytest.mark.parametrize("name", [RESPONSE_FILE, SURFACE_FILE])
def test_a_design_without_its_response_is_named(responded, archive, name):
    (responded / archive.ids[3] / name).unlink()
    with pytest.raises(SurrogateError, match=f"{archive.ids[3]}.*no {name}.*gripforge lab respond"):
        build_dataset([archive.logs_r1], responded, response=True)


def test_retrain_keeps_the_current_models_features_unless_told(tmp_path, responded, archive):
    reg = tmp_path / "reg"
    retrain([archive.logs_r1], responded, reg, kind="gradient_boosting", params={"n_estimators": 20}, n_folds=3)
    out = retrain([], None, reg, kind="gradient_boosting", params={"n_estimators": 20}, n_folds=3, response=True,
                  force_promote=True)
    registry = Registry(reg)
    assert registry.card(out["version"])["feature_spec"]["response"] is True
    assert all(m is not None for m in out["metrics"].values())  # v1 was refit on its own (plain) features
    again = retrain([archive.logs_r2], None, reg, kind="gradient_boosting", params={"n_estimators": 20}, n_folds=3)
    assert registry.card(again["version"])["feature_spec"]["response"] is True  # inherited from the current v2
    pred = predict_designs([responded / archive.ids[0]], reg, objects=["sphere"])
    assert np.isfinite(pred["predictions"][0]["mean_N"])
    (responded / archive.ids[0] / RESPONSE_FILE).unlink()
    with pytest.raises(SurrogateError, match="gripforge lab respond"):
        predict_designs([responded / archive.ids[0]], reg, objects=["sphere"])


def test_predictions_read_by_worker_processes_equal_those_read_in_the_caller(tmp_path, responded, archive,
                                                                          monkeypatch):
    reg = tmp_path / "reg"
    retrain([archive.logs_r1], responded, reg, kind="gradient_boosting", params={"n_estimators": 20}, n_folds=3,
            response=True, force_promote=True)
    runs = [responded / i for i in archive.ids]
    monkeypatch.setattr(parallel, "MIN_ITEMS_PER_WORKER", 4)
    alone = predict_designs(runs, reg, workers=1)
    shared = predict_designs(runs, reg, workers=2)
    assert shared == alone and len(alone["predictions"]) == 3 * len(runs)
    (responded / archive.ids[5] / SURFACE_FILE).unlink()
    with pytest.raises(SurrogateError, match=f"{archive.ids[5]}.*gripforge lab respond"):
        predict_designs(runs, reg, workers=2)


def test_the_synthetic_responses_read_back_and_give_finite_features(tmp_path):
    from surrogate.response import read_response, read_surface
    from surrogate.synthetic import write_synthetic_archive, write_synthetic_responses

    ids = write_synthetic_archive(tmp_path, 2, seed=0)
    write_synthetic_responses([tmp_path / i for i in ids], seed=0)
    surface = read_surface(tmp_path / ids[0])
    assert 2000 < surface.points.shape[0] < 4000 and read_response(tmp_path / ids[1])["collapsed_stroke_mm"] > 0
    f = grasp_contact_features(surface, "coin", (5.0, 0.0, 0.0, 15.0))
    assert f.shape == (len(CONTACT_FEATURES),) and np.all(np.isfinite(f))
