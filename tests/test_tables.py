"""Tables as text (wrapping), markdown and LaTeX; success rates in % everywhere."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from handbench.cli import cli
from handbench.errors import HandbenchError
from handbench.evaluation.report import evaluate_arrays, format_table
from handbench.evaluation.tables import percent, render_table

HEADER = ["method", "mean (mm)", "<= 20 mm (%)"]
ROWS = [["A_1", "8.42", "71.2"], ["B & C", "10.00", "50.0"]]


def test_markdown_and_latex():
    assert render_table(HEADER, ROWS, style="markdown") == (
        "| method | mean (mm) | <= 20 mm (%) |\n"
        "|---|---|---|\n"
        "| A_1 | 8.42 | 71.2 |\n"
        "| B & C | 10.00 | 50.0 |"
    )
    assert render_table(HEADER, ROWS, style="latex") == (
        "\\begin{tabular}{lrr}\n"
        "\\toprule\n"
        "method & mean (mm) & $\\leq$ 20 mm (\\%) \\\\\n"
        "\\midrule\n"
        "A\\_1 & 8.42 & 71.2 \\\\\n"
        "B \\& C & 10.00 & 50.0 \\\\\n"
        "\\bottomrule\n"
        "\\end{tabular}"
    )
    assert percent(0.7124) == "71.2" and percent(None) == "-"
    with pytest.raises(HandbenchError, match="unknown table style 'html'"):
        render_table(HEADER, ROWS, style="html")


def test_wide_text_tables_wrap_repeating_the_method_column():
    header = ["method"] + [f"subject {k} (mm)" for k in range(1, 11)]
    rows = [["ResPEL"] + [f"{k}.00" for k in range(1, 11)]]
    text = render_table(header, rows, width=60)
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 60
    blocks = text.split("\n\n")
    assert len(blocks) == 4 and all(b.startswith("method ") for b in blocks)
    assert all(b.splitlines()[2].startswith("ResPEL ") for b in blocks)
    assert blocks[0].splitlines()[0] == ("method  subject 1 (mm)  subject 2 (mm)  subject 3 (mm)")
    assert blocks[-1].splitlines()[2] == "ResPEL            10.00"


def _result():
    # Two frames, two joints: errors (3, 4) and (30, 5) mm; worst joints 4 and 30 mm.
    gt = np.zeros((2, 2, 3))
    pred = np.array([[[3, 0, 0], [0, 4, 0]], [[0, 0, 30], [5, 0, 0]]], dtype=float)
    result = evaluate_arrays(gt, pred, joint_names=["wrist", "tip_1"])
    return {**result, "label": "toy", "dataset": "nyu", "layout": "nyu14"}


def test_the_evaluation_table_in_every_style():
    result = _result()
    text = format_table([result], within_mm=(5, 30))
    assert text.splitlines()[2].split() == ["toy", "2", "10.50", "50.0", "100.0"]
    assert "<= t mm (%): frames whose worst joint is within t mm (max-frame), in %" in text
    md = format_table([result], style="markdown", within_mm=(5,))
    assert md.splitlines()[0] == (
        "| method | frames | mean (mm) | <= 5 mm (%) | wrist (mm) | tip_1 (mm) |"
    )
    assert md.splitlines()[2] == "| toy | 2 | 10.50 | 50.0 | 16.50 | 4.50 |"
    latex = format_table([result], style="latex")
    assert "toy & 2 & 10.50 & 50.0 & 100.0 & 16.50 & 4.50 \\\\" in latex
    assert latex.splitlines()[-1].startswith("% nyu, 2 joints")
    with pytest.raises(HandbenchError, match=r"--within 90: success rates are known at 0\.\.84"):
        format_table([result], within_mm=(90,))


def test_evaluate_table_option(tmp_path):
    rng = np.random.default_rng(0)
    uvd = np.stack(
        [rng.uniform(200, 440, (6, 14)), rng.uniform(150, 330, (6, 14)),
         rng.uniform(500, 900, (6, 14))], axis=-1,
    )  # fmt: skip
    np.savetxt(tmp_path / "gt.txt", uvd.reshape(6, -1), fmt="%.3f")
    np.savetxt(tmp_path / "p.txt", (uvd + [2, 2, 5]).reshape(6, -1), fmt="%.3f")
    args = ["evaluate", "--pred", str(tmp_path / "p.txt"), "--gt", str(tmp_path / "gt.txt"),
            "--dataset", "nyu"]  # fmt: skip
    doc = json.loads(CliRunner().invoke(cli, [*args, "--json"]).output)
    out = CliRunner().invoke(cli, [*args, "--table", "markdown", "--within", "10"]).output
    row = out.splitlines()[2].split(" | ")
    assert row[0] == "| p" and row[2] == f"{doc['mean_error_mm']:.2f}"
    assert row[3] == percent(doc["fraction_within"]["max-frame"][10])
    assert len(row) == 4 + 14  # method, frames, mean, <= 10 mm, the 14 joints
