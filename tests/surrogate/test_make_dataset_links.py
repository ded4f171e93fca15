"""experiments/surrogate/make_dataset.py: which run folders become the dataset's designs, and in which round."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "surrogate" / "make_dataset.py"


def _script():
    spec = importlib.util.spec_from_file_location("make_dataset", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(folder: Path, finished: bool = True) -> None:
    folder.mkdir(parents=True)
    if finished:
        (folder / "result.json").write_text("{}")


def test_campaign_runs_are_linked_by_campaign_and_run_one_round_per_campaign(tmp_path):
    for camp, runs in (("open-s3", ("full-a", "full-b")), ("closed-s3", ("scr-c", "full-d"))):
        for r in runs:
            _run(tmp_path / camp / "designs" / r)
    _run(tmp_path / "open-s3" / "designs" / "full-unfinished", finished=False)
    out = tmp_path / "out"
    rounds = _script().link_campaigns(out, [tmp_path / "open-s3", tmp_path / "closed-s3"])
    assert rounds == {"c01": ["open-s3-full-a", "open-s3-full-b"], "c02": ["closed-s3-full-d", "closed-s3-scr-c"]}
    link = out / "designs" / "closed-s3-scr-c"
    assert link.is_symlink() and link.resolve() == (tmp_path / "closed-s3" / "designs" / "scr-c").resolve()
    assert not os.path.isabs(os.readlink(link))  # relative: the dataset folder can move with its runs
    # a second call (a resumed build) finds the links in place and returns the same rounds
    assert _script().link_campaigns(out, [tmp_path / "open-s3", tmp_path / "closed-s3"]) == rounds


def test_a_campaign_without_finished_runs_stops_the_build_naming_it(tmp_path):
    _run(tmp_path / "empty" / "designs" / "full-x", finished=False)
    with pytest.raises(SystemExit, match="empty"):
        _script().link_campaigns(tmp_path / "out", [tmp_path / "empty"])


def test_the_default_report_folder_never_overwrites_another_acceptance_run():
    module = _script()
    folders = {module.default_report(runs, sets, response) for runs in (True, False) for sets in (True, False)
               for response in (True, False)}
    assert len(folders) == 6  # --from-runs decides over --from-sets; with --response every folder gets its twin
    assert module.default_report(True, True, True).endswith("acceptance-520-response")
