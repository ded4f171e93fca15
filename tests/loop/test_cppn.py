"""CPPN genome: pinned conventions, determinism, serialisation, schedule, initial designs."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from loop.design.cppn import (
    ACTIVATIONS,
    SCHEMA,
    Genome,
    Layer,
    genome_for_design,
    initial_design,
    layers_for_design,
    pattern,
    random_genome,
    scale_to_mean,
)
from loop.errors import LoopError


def _sig(a):
    return 1.0 / (1.0 + np.exp(-a))


def _one_unit(act: str, weights, scale: float = 1.0, out_w: float = 1.0, out_b: float = 0.0) -> Genome:
    return Genome((Layer((act,), (tuple(weights),), (0.0,)),), (out_w,), out_b, scale)


def _genomes(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [genome_for_design(int(ii), rng, units=int(rng.integers(1, 9))) for ii in rng.integers(0, 100, n)]


# --- pinned conventions ------------------------------------------------------------
def test_inputs_are_element_centres_in_minus_one_one_along_x_then_z():
    nx, nz = 5, 4
    px = pattern(_one_unit("identity", (1, 0, 0, 0)), (nx, nz))
    pz = pattern(_one_unit("identity", (0, 1, 0, 0)), (nx, nz))
    x = (2 * np.arange(nx) + 1) / nx - 1
    z = (2 * np.arange(nz) + 1) / nz - 1
    assert px.shape == (nx, nz)
    np.testing.assert_allclose(px, np.broadcast_to(_sig(x)[:, None], (nx, nz)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(pz, np.broadcast_to(_sig(z)[None, :], (nx, nz)), rtol=0, atol=1e-15)
    # the pattern is centred: mirror symmetric in x for an input that is even in x
    pd = pattern(_one_unit("identity", (0, 0, 1, 0)), (nx, nz))
    np.testing.assert_allclose(pd, pd[::-1, :], atol=1e-15)


def test_activation_and_coordinate_scaling_are_pinned():
    nx, nz, s = 7, 6, 2.5
    x = (2 * np.arange(nx) + 1) / nx - 1
    z = (2 * np.arange(nz) + 1) / nz - 1
    X, Z = np.meshgrid(x, z, indexing="ij")
    D = np.hypot(X, Z)
    cases = {
        "sin": (np.sin(s * Z), (0, 1, 0, 0)),  # sin(a), not sin(5a)
        "gaussian": (np.exp(-((s * D) ** 2)), (0, 0, 1, 0)),  # exp(-a^2), not exp(-a^2/2)
        "sigmoid": (_sig(s * X), (1, 0, 0, 0)),
        "identity": (np.full_like(X, 0.75), (0, 0, 0, 0.75)),  # the bias input is 1 and is not scaled
    }
    for act, (hidden, w) in cases.items():
        got = pattern(_one_unit(act, w, scale=s), (nx, nz))
        np.testing.assert_allclose(got, _sig(hidden), rtol=0, atol=1e-14, err_msg=act)


def test_pattern_is_deterministic_and_in_unit_interval():
    g = random_genome(np.random.default_rng(7), 4)
    a, b = pattern(g, (30, 12)), pattern(g, (30, 12))
    assert np.array_equal(a, b)
    assert a.min() > 0.0 and a.max() <= 1.0
    assert random_genome(np.random.default_rng(7), 4) == g
    assert random_genome(np.random.default_rng(8), 4) != g


def test_random_genome_structure():
    g = random_genome(np.random.default_rng(1), 3, units=(5, 2, 7), coord_scale=3.0)
    assert [layer.units for layer in g.layers] == [5, 2, 7]
    assert [layer.n_inputs for layer in g.layers] == [4, 5, 2]
    assert len(g.output_weights) == 7
    assert g.coord_scale == 3.0 and g.schema == SCHEMA
    assert set(a for layer in g.layers for a in layer.activations) <= set(ACTIVATIONS)
    only_sin = random_genome(np.random.default_rng(1), 2, activations=("sin",))
    assert all(a == "sin" for layer in only_sin.layers for a in layer.activations)


def test_genome_is_frozen_and_hashable():
    g = random_genome(np.random.default_rng(2), 2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.coord_scale = 3.0  # type: ignore[misc]
    assert hash(g) == hash(Genome.from_json(g.to_json()))


# --- schedule ----------------------------------------------------------------------
def test_layer_schedule_follows_paper():
    assert [layers_for_design(ii) for ii in (0, 9, 10, 19, 20, 55, 99, 100)] == [1, 1, 2, 2, 3, 6, 10, 11]
    rng = np.random.default_rng(0)
    assert [genome_for_design(ii, rng).n_layers for ii in range(0, 100, 10)] == list(range(1, 11))
    with pytest.raises(LoopError, match="design number"):
        layers_for_design(-1)


# --- serialisation -----------------------------------------------------------------
def test_json_round_trip_is_exact():
    for g in _genomes(40):
        text = g.to_json()
        back = Genome.from_json(text)
        assert back == g
        assert back.to_json() == text
        assert np.array_equal(pattern(back, (9, 5)), pattern(g, (9, 5)))
    assert json.loads(text)["schema"] == SCHEMA


def test_params_round_trip_is_exact_and_flat():
    for g in _genomes(40, seed=1):
        params = g.to_params()
        assert all(isinstance(v, (str, int, float)) for v in params.values())
        assert Genome.from_params(params) == g
    assert params["n_layers"] == g.n_layers
    assert params["l0.units"] == g.layers[0].units
    assert params["l0.w0_3"] == g.layers[0].weights[0][3]
    assert params["out.b"] == g.output_bias


def test_bad_json_fields_are_named():
    g = random_genome(np.random.default_rng(3), 2, units=4)
    good = g.to_dict()

    def broken(edit):
        d = json.loads(json.dumps(good))
        edit(d)
        return json.dumps(d)

    cases = [
        (
            lambda d: d["layers"][1]["activations"].__setitem__(2, "tanh"),
            r"genome\.layers\[1\]\.activations\[2\]: unknown activation 'tanh'",
        ),
        (
            lambda d: d["layers"][0]["weights"][1].__setitem__(0, "x"),
            r"genome\.layers\[0\]\.weights\[1\]\[0\] must be a number",
        ),
        (lambda d: d["layers"][0].__setitem__("bias", [0.0]), r"genome\.layers\[0\]\.bias has 1 entries"),
        (lambda d: d.__setitem__("schema", "gripforge.cppn/0"), r"genome\.schema"),
        (lambda d: d.__setitem__("coord_scale", -1.0), r"genome\.coord_scale must be positive"),
        (lambda d: d["output"].__setitem__("activation", "identity"), r"genome\.output\.activation"),
        (lambda d: d.pop("layers"), r"genome lacks field\(s\) \['layers'\]"),
        (lambda d: d.__setitem__("colour", 1), r"unknown field\(s\) \['colour'\]"),
        (lambda d: d["layers"][1]["weights"][0].append(1.0), r"genome\.layers\[1\]\.weights rows"),
    ]
    for edit, msg in cases:
        with pytest.raises(LoopError, match=msg):
            Genome.from_json(broken(edit))
    with pytest.raises(LoopError, match="could not be parsed"):
        Genome.from_json("{not json")
    with pytest.raises(LoopError, match="unknown activation 'relu'"):
        Layer(("relu",), ((1.0, 0.0, 0.0, 0.0),), (0.0,))
    with pytest.raises(LoopError, match="must be finite"):
        Layer(("sin",), ((math.nan, 0.0, 0.0, 0.0),), (0.0,))
    assert issubclass(LoopError, ValueError)


def test_bad_params_are_named():
    params = random_genome(np.random.default_rng(4), 1, units=2).to_params()
    missing = dict(params)
    del missing["l0.w1_2"]
    with pytest.raises(LoopError, match="lack 'l0.w1_2'"):
        Genome.from_params(missing)
    with pytest.raises(LoopError, match="fit no field"):
        Genome.from_params({**params, "l0.w9_9": 1.0})
    with pytest.raises(LoopError, match="unknown activation"):
        Genome.from_params({**params, "l0.act1": "cos"})


# --- initial designs ---------------------------------------------------------------
@pytest.mark.parametrize("limit", [0.05, 0.1, 0.2, 0.5, 0.9, 0.999, 1.0])
def test_mean_meets_limit_exactly_after_clipping(limit):
    clipped = 0
    for g in _genomes(60, seed=int(limit * 1000)):
        (x,) = initial_design(g, (24, 12), [limit])
        assert abs(x.mean() - limit) <= 1e-9
        assert x.min() >= 0.0 and x.max() <= 1.0
        clipped += bool(np.any(x == 1.0))
    if 0.5 <= limit < 1.0:
        assert clipped > 0  # the clipped branch was exercised


def test_scaling_is_the_papers_linear_rule_when_nothing_clips():
    p = np.random.default_rng(0).uniform(0.2, 0.6, size=(10, 8))
    x = scale_to_mean(p, 0.1)
    assert x.max() < 1.0
    np.testing.assert_allclose(x, p * 0.1 / p.mean(), rtol=1e-14)


def test_clipped_scaling_keeps_order_and_saturates_the_largest():
    p = np.random.default_rng(1).uniform(0.0, 1.0, size=400)
    x = scale_to_mean(p, 0.8)
    assert abs(x.mean() - 0.8) < 1e-12
    order = np.argsort(p)
    assert np.all(np.diff(x[order]) >= 0)
    sat = x == 1.0
    assert sat.any() and p[sat].min() >= p[~sat].max()
    ratio = x[~sat] / p[~sat]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-13)  # one common factor t below saturation


def test_degenerate_patterns():
    np.testing.assert_array_equal(scale_to_mean(np.full((4, 3), 0.37), 0.2), np.full((4, 3), 0.2))
    np.testing.assert_array_equal(scale_to_mean(np.zeros((4, 3)), 0.2), np.full((4, 3), 0.2))
    np.testing.assert_array_equal(scale_to_mean(np.random.default_rng(0).random(5), 1.0), np.ones(5))
    few = np.array([0.5, 0.0, 0.0, 0.0])  # scaling alone cannot reach 0.4: the zeros are lifted
    x = scale_to_mean(few, 0.4)
    np.testing.assert_allclose(x, [1.0, 0.2, 0.2, 0.2])
    # a saturated sigmoid (constant 1 pattern) still meets the limit
    sat = _one_unit("identity", (0, 0, 0, 1), out_w=1000.0)
    (x,) = initial_design(sat, (6, 6), [0.3])
    np.testing.assert_array_equal(x, np.full((6, 6), 0.3))


def test_three_d_design_copies_pattern_along_y():
    g = random_genome(np.random.default_rng(5), 3)
    limits = (0.2, 0.1, 0.05)
    flat = initial_design(g, (10, 15), limits)
    solid = initial_design(g, (10, 7, 15), limits)
    assert len(solid) == 3
    for x2, x3, lim in zip(flat, solid, limits, strict=True):
        assert x3.shape == (10, 7, 15)
        for j in range(7):
            np.testing.assert_array_equal(x3[:, j, :], x2)
        assert abs(x3.mean() - lim) <= 1e-9
    assert not np.array_equal(solid[0][:, 0, :], solid[0][:, 0, ::-1])  # the pattern lies in (x, z)


def test_initial_design_accepts_a_grid_object():
    from fem.mesh.grid import Grid

    g = random_genome(np.random.default_rng(6), 1)
    (a,) = initial_design(g, Grid((8, 3, 5), (1.0, 1.0, 1.0)), [0.25])
    (b,) = initial_design(g, (8, 3, 5), [0.25])
    assert np.array_equal(a, b)


def test_bad_limits_are_named():
    g = random_genome(np.random.default_rng(0), 1)
    for bad in (0.0, 1.5, -0.2):
        with pytest.raises(LoopError, match=r"limits\[1\] = .* is outside \(0, 1\]"):
            initial_design(g, (4, 4), [0.2, bad])
    with pytest.raises(LoopError, match=r"limits\[0\] must be a number"):
        initial_design(g, (4, 4), ["0.2"])
    with pytest.raises(LoopError, match="limits is empty"):
        initial_design(g, (4, 4), [])
    with pytest.raises(LoopError, match="grid_shape"):
        initial_design(g, (4,), [0.2])
