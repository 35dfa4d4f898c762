"""A benchmark folder missing some of the protocol's test runs is evaluated and said so loudly:
counts in every result, the Markdown table and results.json."""
import dataclasses
import json
import logging

from minkunext.evaluation.benchmark import evaluate
from minkunext.evaluation.report import results_markdown, write_results
from minkunext.models import create_model

from test_pnv import _toy_area


def test_missing_test_runs_are_counted_and_reported(tmp_path, caplog):
    toy = _toy_area(tmp_path, runs=3, per_run=8)  # run0, run1, run2 on disk
    named = dataclasses.replace(toy, test_runs=("run0", "run1", "runX", "run2", "runY"))
    model = create_model("minkloc3d", planes=(4, 4, 4), descriptor_dim=8)
    with caplog.at_level(logging.WARNING, logger="minkunext.evaluation.benchmark"):
        res = evaluate(model, tmp_path, areas=[named], progress=False)
    r = res["toy"]
    assert (r["runs_evaluated"], r["runs_in_protocol"], r["missing_runs"]) == (3, 5, ["runX", "runY"])
    assert (res["mean"]["runs_evaluated"], res["mean"]["runs_in_protocol"]) == (3, 5)
    assert "only 3 of the protocol's 5 test runs" in caplog.text and "runX, runY" in caplog.text
    as_oxford = {"oxford": r, "mean": res["mean"]}  # beside the paper's rows
    md = results_markdown(as_oxford)
    ours = md.splitlines()[2]
    assert ours.count("(3 of 5 runs)") == 2  # the area's cell and the mean's
    assert "**oxford: 3 of the protocol's 5 test runs evaluated** (missing: runX, runY)" in md
    files = write_results(as_oxford, tmp_path / "out", bootstrap=None)
    saved = json.loads(files["json"].read_text())
    assert saved["oxford"]["missing_runs"] == ["runX", "runY"]
    assert saved["mean"]["runs_evaluated"] == 3 and saved["mean"]["runs_in_protocol"] == 5


def test_complete_folder_has_no_note(tmp_path):
    toy = _toy_area(tmp_path, runs=3, per_run=8)
    model = create_model("minkloc3d", planes=(4, 4, 4), descriptor_dim=8)
    res = evaluate(model, tmp_path, areas=[dataclasses.replace(toy, test_runs=("run0", "run2"))],
                   progress=False)
    assert (res["toy"]["runs_evaluated"], res["toy"]["runs_in_protocol"]) == (2, 2)
    assert res["toy"]["missing_runs"] == []
    md = results_markdown({"oxford": res["toy"], "mean": res["mean"]})
    assert " runs)" not in md and "test runs evaluated" not in md
