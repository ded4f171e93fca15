"""Datasets: resampling keeps volume, splits never leak a design, fingerprints follow the data, logs are checked."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fem.cad.voxels import material_occupancy
from surrogate.archive import read_design
from surrogate.dataset import build_dataset, query_dataset
from surrogate.errors import SurrogateError
from surrogate.features import cascade_occupancy
from surrogate.resample import overlap_weights, resample_cells, to_canonical
from surrogate.schema import LOG_COLUMNS, campaign_round, read_log_store
from surrogate.splits import group_kfold, round_splits, validation_split
from surrogate.synthetic import synthetic_dataset

# --- resampling -----------------------------------------------------------------------------


@pytest.mark.parametrize("src, dst", [((25, 25, 50), (16, 16, 32)), ((8, 8, 16), (16, 16, 32)),
                                      ((7, 5, 13), (16, 16, 32)), ((16, 16, 32), (16, 16, 32)),
                                      ((33, 3, 70), (16, 16, 32))])
def test_resampling_preserves_volume_fractions(src, dst):
    rng = np.random.default_rng(0)
    fields = rng.uniform(size=(3, *src))
    out = resample_cells(fields, dst)
    assert out.shape == (3, *dst)
    np.testing.assert_allclose(out.mean(axis=(1, 2, 3)), fields.mean(axis=(1, 2, 3)), rtol=0, atol=1e-12)
    assert out.min() >= fields.min() - 1e-12 and out.max() <= fields.max() + 1e-12  # averages stay in range


def test_overlap_weights_rows_average_and_columns_conserve():
    W = overlap_weights(7, 16)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(W.sum(axis=0), 16 / 7, atol=1e-14)
    np.testing.assert_array_equal(overlap_weights(5, 5), np.eye(5))


def test_2d_designs_are_extruded_along_y_with_their_volume():
    rng = np.random.default_rng(1)
    section = rng.uniform(size=(2, 10, 20))
    canon = to_canonical(section)
    assert canon.shape == (2, 16, 16, 32)
    np.testing.assert_array_equal(canon, np.repeat(canon[:, :, :1, :], 16, axis=2))
    np.testing.assert_allclose(canon.mean(axis=(1, 2, 3)), section.mean(axis=(1, 2)), atol=1e-12)


def test_cascade_occupancy_thresholds_to_the_fem_material_map():
    rng = np.random.default_rng(2)
    r = (rng.uniform(size=(3, 6, 5, 4)) > 0.5).astype(float)
    phi = cascade_occupancy(r)
    for got, want in zip(phi > 0.5, material_occupancy(list(r), 0.5), strict=True):
        np.testing.assert_array_equal(got, want)
    soft = rng.uniform(size=(3, 6, 5, 4))
    np.testing.assert_allclose(cascade_occupancy(soft).sum(axis=0), soft[0], atol=1e-14)  # shares sum to solid


def test_read_design_keeps_occupancy_volume_across_grids(archive):
    for did in archive.ids[:4]:  # the synthetic archive cycles 8^2x16, 12^2x24, 16^2x32 and a 10x20 2D grid
        rec = read_design(archive.designs / did)
        with np.load(archive.designs / did / "design.npz") as d:
            r = d["r"]
        assert rec.fields.shape == (3, 16, 16, 32) and rec.fields.dtype == np.float32
        np.testing.assert_allclose(rec.fields.mean(axis=(1, 2, 3)), cascade_occupancy(r).reshape(3, -1).mean(1),
                                   atol=1e-6)
        result = json.loads((archive.designs / did / "result.json").read_text())
        assert rec.scalars["strain_energy_mJ"] == result["strain_energy_mJ"]
        assert rec.volume_mm3["A-85"] == result["threshold_volumes"]["A-85"]["volume_mm3"]


# --- splits ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("n_splits", [2, 3, 5])
def test_grouped_folds_never_leak_a_design(seed, n_splits):
    rng = np.random.default_rng(seed)
    groups = np.repeat([f"d{i}" for i in range(23)], rng.integers(1, 30, 23))
    folds = group_kfold(groups, n_splits, seed)
    tests = np.concatenate([t for _, t in folds])
    np.testing.assert_array_equal(np.sort(tests), np.arange(len(groups)))  # each row tested exactly once
    for train, test in folds:
        assert not set(groups[train]) & set(groups[test])
        assert len(train) + len(test) == len(groups)
    sizes = [len(t) for _, t in folds]
    assert max(sizes) - min(sizes) <= np.bincount(np.unique(groups, return_inverse=True)[1]).max()


def test_grouped_folds_are_seeded():
    groups = np.repeat([f"d{i}" for i in range(20)], 3)
    a, b, c = (group_kfold(groups, 4, s) for s in (0, 0, 1))
    assert all(np.array_equal(x[1], y[1]) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x[1], y[1]) for x, y in zip(a, c, strict=True))
    with pytest.raises(SurrogateError, match="cannot fill 30 folds"):
        group_kfold(groups, 30)


def test_round_splits_train_on_earlier_rounds_and_hold_out_new_designs():
    rounds = np.array(["r1"] * 4 + ["r2"] * 4 + ["r3"] * 4)
    groups = np.array(["a", "a", "b", "b", "b", "c", "c", "d", "a", "e", "e", "f"])
    splits = round_splits(rounds, groups)
    assert [s[2] for s in splits] == ["r2", "r3"]
    earlier = {"r2": {"r1"}, "r3": {"r1", "r2"}}
    for train, test, name in splits:
        assert set(rounds[train].tolist()) == earlier[name] and set(rounds[test].tolist()) == {name}
        assert not set(groups[train]) & set(groups[test])
    np.testing.assert_array_equal(splits[0][1], [5, 6, 7])  # b was seen in r1, so only c and d are tested


def test_validation_split_is_grouped():
    groups = np.repeat(np.arange(10).astype(str), 5)
    train, val = validation_split(groups, 0.2, np.random.default_rng(0))
    assert len(set(groups[val])) == 2 and not set(groups[train]) & set(groups[val])


def test_dataset_folds_never_leak_a_design(archive):
    ds = build_dataset([archive.logs_r1, archive.logs_r2], archive.designs)
    from surrogate.splits import design_folds

    for train, test in design_folds(ds, 4, 3):
        assert not set(ds.subset(train).design_ids) & set(ds.subset(test).design_ids)


def test_campaign_round_comes_from_plan_prefix_or_round_column(tmp_path, archive):
    assert campaign_round("r03/sphere-grid") == "r03"
    assert campaign_round("round7-a") == "round7" and campaign_round("plain") == "plain"
    ds = build_dataset([archive.logs_r1, archive.logs_r2], archive.designs)
    assert sorted(set(ds.rounds.tolist())) == ["r01", "r02"]
    table = pq.read_table(next(archive.logs_r2.glob("*.parquet")))
    pq.write_table(table.append_column("round", pa.array([5] * table.num_rows)), tmp_path / "x.parquet")
    rows = read_log_store([tmp_path])
    assert set(rows.columns["round"].tolist()) == {"5"}


# --- joining, fingerprints ------------------------------------------------------------------


def test_dataset_joins_every_grasp_with_its_design(archive):
    ds = build_dataset([archive.logs_r1, archive.logs_r2], archive.designs)
    n_rows = sum(pq.read_metadata(p).num_rows for d in (archive.logs_r1, archive.logs_r2) for p in d.glob("*.parquet"))
    assert len(ds) == n_rows and ds.n_designs == len(archive.ids)
    assert ds.voxels.shape == (24, 3, 16, 16, 32) and ds.tabular().shape == (n_rows, len(ds.spec.tabular_names))
    se = ds.spec.tabular_names.index("strain_energy_mJ")
    for k in (0, len(ds) // 2, len(ds) - 1):
        result = json.loads((archive.designs / ds.groups[k] / "result.json").read_text())
        assert ds.tabular()[k, se] == result["strain_energy_mJ"]
        assert ds.design_ids[ds.design_index[k]] == ds.groups[k]
    obj = ds.scene[:, :3]
    assert np.all(obj.sum(axis=1) == 1) and len(ds.log_files) == 3


def test_fingerprint_ignores_file_split_but_follows_the_data(tmp_path, archive):
    base = build_dataset([archive.logs_r1], archive.designs)
    table = pa.concat_tables([pq.read_table(p) for p in sorted(archive.logs_r1.glob("*.parquet"))])
    (tmp_path / "one").mkdir()
    pq.write_table(table, tmp_path / "one" / "all.parquet")
    assert build_dataset([tmp_path / "one"], archive.designs).fingerprint == base.fingerprint

    force = table.column("force_N").to_numpy().copy()
    force[3] += 0.01
    (tmp_path / "edit").mkdir()
    pq.write_table(table.set_column(table.column_names.index("force_N"), "force_N", pa.array(force)),
                   tmp_path / "edit" / "all.parquet")
    assert build_dataset([tmp_path / "edit"], archive.designs).fingerprint != base.fingerprint

    designs = tmp_path / "designs"
    shutil.copytree(archive.designs, designs)
    did = table.column("design_id")[0].as_py()
    result = json.loads((designs / did / "result.json").read_text())
    result["strain_energy_mJ"] *= 1.001
    (designs / did / "result.json").write_text(json.dumps(result))
    assert build_dataset([archive.logs_r1], designs).fingerprint != base.fingerprint
    assert base.subset(np.arange(10)).fingerprint != base.fingerprint


def test_query_dataset_is_every_design_and_object_at_the_centre(archive):
    recs = [read_design(archive.designs / i) for i in archive.ids[:3]]
    spec = build_dataset([archive.logs_r1], archive.designs).spec
    q = query_dataset(recs, spec, ("sphere", "coin"))
    assert len(q) == 6 and np.all(np.isnan(q.y)) and q.centre_mask().all() and not q.has_target


# --- malformed input ------------------------------------------------------------------------


def _write(tmp_path, table, name="bad.parquet"):
    folder = tmp_path / "logs"
    folder.mkdir(exist_ok=True)
    pq.write_table(table, folder / name)
    return folder


def _good_table(archive):
    return pq.read_table(next(archive.logs_r2.glob("*.parquet")))


def test_logs_missing_columns_fail_naming_them(tmp_path, archive):
    table = _good_table(archive).drop_columns(["force_N", "cycle"])
    with pytest.raises(SurrogateError, match="missing column.*cycle, force_N") as err:
        read_log_store([_write(tmp_path, table)])
    assert "bad.parquet" in str(err.value)


def test_logs_malformed_columns_fail_naming_them(tmp_path, archive):
    table = _good_table(archive)
    table = table.set_column(table.column_names.index("force_N"), "force_N",
                             pa.array([str(v) for v in table.column("force_N").to_pylist()]))
    with pytest.raises(SurrogateError, match="malformed column.*force_N is string, needs float"):
        read_log_store([_write(tmp_path, table)])


@pytest.mark.parametrize("column, value, needs", [("object", "banana", "objects must be one of"),
                                                  ("force_N", -1.0, ">= 0"), ("vacuum_kPa", 60.0, "negative"),
                                                  ("design_id", None, "null")])
def test_logs_bad_values_fail_naming_the_column(tmp_path, archive, column, value, needs):
    table = _good_table(archive)
    col = table.column(column).to_pylist()
    col[2] = value
    typ = table.schema.field(column).type
    table = table.set_column(table.column_names.index(column), column, pa.array(col, type=typ))
    with pytest.raises(SurrogateError, match=f"'{column}'.*{needs}"):
        read_log_store([_write(tmp_path, table)])


def test_unknown_designs_and_paths_are_named(tmp_path, archive):
    table = _good_table(archive)
    ids = table.column("design_id").to_pylist()
    ids[0] = "ghost"
    folder = _write(tmp_path, table.set_column(0, "design_id", pa.array(ids)))
    with pytest.raises(SurrogateError, match=r"no run folder for design_id \['ghost'\]"):
        build_dataset([folder], archive.designs)
    assert len(build_dataset([folder], archive.designs, on_missing_design="drop")) == table.num_rows - 1
    with pytest.raises(SurrogateError, match="no such folder"):
        read_log_store([tmp_path / "nowhere"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SurrogateError, match="holds no \\*.parquet"):
        read_log_store([tmp_path / "empty"])
    with pytest.raises(SurrogateError, match="design archive .*no such folder"):
        build_dataset([archive.logs_r2], tmp_path / "no-archive")
    assert list(LOG_COLUMNS)[:2] == ["design_id", "object"]


def test_in_memory_dataset_matches_the_schema():
    ds = synthetic_dataset(6, law="easy")
    assert ds.has_target and len(ds) == 6 * 3 * 5 and ds.centre_mask().sum() == 6 * 3


def test_hidden_files_in_a_store_are_not_read(tmp_path, archive):
    store = tmp_path / "store"
    shutil.copytree(archive.logs_r2, store / "parts")
    n = len(read_log_store([store]))
    shutil.copy(next(archive.logs_r1.glob("*.parquet")), store / "parts" / ".part-tmp.parquet")
    (store / ".hidden").mkdir()
    shutil.copy(next(archive.logs_r1.glob("*.parquet")), store / ".hidden" / "x.parquet")
    assert len(read_log_store([store])) == n
