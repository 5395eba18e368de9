"""The one KEY=VALUE parser behind ``--set`` (train, benchmark) and ``-O`` (prepare)."""

from __future__ import annotations

import pytest

from handbench.cli.options import parse_pairs, parse_value
from handbench.errors import HandbenchError


@pytest.mark.parametrize(
    "text, value",
    [
        ("64", 64), ("0.5", 0.5), ("-1e-3", -0.001), ("true", True), ("Yes", True),
        ("off", False), ("None", None), ("null", None), ("256,512", (256, 512)),
        ("[1, 2]", (1, 2)), ("[[1, 2], 3]", ((1, 2), 3)), ("2:250", {"2": 250}),
        ("2:250,3:200.5", {"2": 250, "3": 200.5}), ("", ()), ("detection", "detection"),
        ("/data/nyu test", "/data/nyu test"), ("Subject_2/close_milk/4", "Subject_2/close_milk/4"),
        ("[not json", "[not json"), ("a,b", ("a", "b")),
    ],
)  # fmt: skip
def test_values(text, value):
    assert parse_value(text) == value and type(parse_value(text)) is type(value)


def test_pairs_and_errors():
    assert parse_pairs(["width=64", "train-points=256,512"], "--set") == {
        "width": 64, "train_points": (256, 512),
    }  # fmt: skip
    with pytest.raises(HandbenchError, match=r"-O expects KEY=VALUE, got 'views'"):
        parse_pairs(["views"], "-O")
