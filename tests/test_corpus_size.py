"""AP against corpus size (experiments.corpus_size): the points read from a benchmark report, and the plot."""

import json

import pytest

from experiments.corpus_size import corpus_size_points, main


def _row(detector, split, ap):
    return {"detector": detector, "split": split, "AP": ap, "AP_ci95": 2.0}


REPORT = {"rows": [_row("FlexLoG-heatmap [default]", "ycb", 40.0), _row("FlexLoG-heatmap [shapes50]", "ycb", 30.0),
                   _row("FlexLoG-heatmap [wider]", "ycb", 41.0), _row("antipodal", "ycb", 25.0),
                   _row("FlexLoG-heatmap [shapes50]", "novel", 35.0), _row("FlexLoG-heatmap [default]", "novel", 38.0)]}


def test_points_are_ordered_by_size_and_leave_other_variants_out():
    points = corpus_size_points(REPORT, {"default": 1462, "shapes50": 50})
    assert [(p["size"], p["AP"]) for p in points["ycb"]] == [(50, 30.0), (1462, 40.0)]
    assert [p["label"] for p in points["novel"]] == ["shapes50", "default"]
    with pytest.raises(ValueError, match="no FlexLoG-heatmap rows for \\['shapes9'\\]"):
        corpus_size_points(REPORT, {"shapes9": 9})


def test_cli_writes_the_plot_and_its_numbers(tmp_path, capsys):
    report = tmp_path / "report.json"
    report.write_text(json.dumps(REPORT))
    out = tmp_path / "plot.png"
    assert main(["--report", str(report), "--out", str(out), "shapes50=50", "default=all"]) == 0
    assert out.stat().st_size > 5000
    numbers = json.loads(out.with_suffix(".json").read_text())
    assert numbers["baseline"] == {"ycb": 25.0} and numbers["points"]["ycb"][1]["size"] > 1000
    assert "ycb: 50 shapes 30.0" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--report", str(report), "--out", str(out), "shapes50=lots"])
    assert "positive count or 'all'" in capsys.readouterr().err
