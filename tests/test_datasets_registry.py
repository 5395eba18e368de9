"""The corpus registry: built-ins, entry-point plug-ins, errors; the shared text helpers."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import sys
import types

import numpy as np
import pytest

import handbench.datasets as registry
from handbench.datasets import (
    CorpusSpec,
    corpora,
    corpus_names,
    get_corpus,
    parse_shard,
    prepare_splits,
)
from handbench.datasets._text import read_annotation, split_name
from handbench.errors import HandbenchError, InputFormatError


def test_builtins_are_listed_without_importing_them():
    for mod in ("nyu", "bighand", "fhad", "hands2017"):
        sys.modules.pop(f"handbench.datasets.{mod}", None)
    registry._loaded.clear()
    names = corpus_names()
    assert names[:4] == ["nyu", "bighand", "fhad", "hands2017"]
    assert "handbench.datasets.nyu" not in sys.modules


def test_every_builtin_spec_is_complete():
    for name, spec in corpora().items():
        assert spec.name == name and isinstance(spec, CorpusSpec)
        assert spec.citation.lstrip().startswith("@") and spec.homepage.startswith("http")
        assert spec.download and spec.expected_tree
        assert spec.depth_range_mm[0] < spec.depth_range_mm[1] and spec.cube_mm > 0
        assert spec.prepare.__name__ == f"prepare_{name}"
        assert set(prepare_splits(spec)) >= {"train", "test"} or name == "msra"


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(HandbenchError, match=r"unknown dataset 'stb': known datasets are nyu, "):
        get_corpus("stb")


def _fake_entry_points(monkeypatch, *eps):
    real = importlib.metadata.entry_points

    def entry_points(**kw):
        if kw.get("group") == registry.ENTRY_POINT_GROUP:
            return importlib.metadata.EntryPoints(eps)
        return real(**kw)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    registry._loaded.pop("toy", None)


def test_an_entry_point_plugin_is_found_and_loaded_lazily(monkeypatch):
    toy = dataclasses.replace(get_corpus("hands2017"), name="toy", title="Toy corpus")
    module = types.ModuleType("handbench_toy_plugin")
    module.SPEC = toy
    monkeypatch.setitem(sys.modules, "handbench_toy_plugin", module)
    ep = importlib.metadata.EntryPoint(
        "toy", "handbench_toy_plugin:SPEC", registry.ENTRY_POINT_GROUP
    )
    _fake_entry_points(monkeypatch, ep)
    assert corpus_names()[-1] == "toy"
    assert get_corpus("toy") is toy
    assert "toy" in corpora()


def test_broken_plugins_give_one_line(monkeypatch):
    eps = [
        importlib.metadata.EntryPoint("toy", "no_such_module_xyz:SPEC", registry.ENTRY_POINT_GROUP),
    ]
    _fake_entry_points(monkeypatch, *eps)
    with pytest.raises(HandbenchError, match=r"cannot load the plug-in corpus 'toy'"):
        get_corpus("toy")
    module = types.ModuleType("handbench_bad_plugin")
    module.SPEC = 42
    monkeypatch.setitem(sys.modules, "handbench_bad_plugin", module)
    ep = importlib.metadata.EntryPoint(
        "toy", "handbench_bad_plugin:SPEC", registry.ENTRY_POINT_GROUP
    )
    _fake_entry_points(monkeypatch, ep)
    with pytest.raises(HandbenchError, match=r"is a int, not a CorpusSpec"):
        get_corpus("toy")


def test_a_plugin_cannot_shadow_a_builtin(monkeypatch):
    ep = importlib.metadata.EntryPoint("nyu", "elsewhere:SPEC", registry.ENTRY_POINT_GROUP)
    _fake_entry_points(monkeypatch, ep)
    with pytest.warns(UserWarning, match="is a built-in corpus"):
        names = corpus_names()
    assert names.count("nyu") == 1


def test_parse_shard():
    assert (
        parse_shard("1/4") == (1, 4) and parse_shard((0, 2)) == (0, 2) and parse_shard(None) is None
    )
    for bad in ("4/4", "a/b", "3", (-1, 2)):
        with pytest.raises(HandbenchError, match="shard must be i/n"):
            parse_shard(bad)


# --- _text -----------------------------------------------------------------------------------
def test_split_name_variants():
    assert split_name("image_D00000001.png\t1\t2\t") == ("image_D00000001.png", "\t1\t2\t")
    assert split_name("  a b/c d.PNG 3 4") == ("a b/c d.PNG", " 3 4")
    assert split_name("12 13") == ("12", " 13")


def test_fast_and_slow_paths_agree(tmp_path):
    rng = np.random.default_rng(0)
    values = np.round(rng.uniform(-500, 900, (5, 6)), 3)
    lines = [f"f{i}.png " + "\t".join(map(str, row)) + "\t" for i, row in enumerate(values)]
    path = tmp_path / "ann.txt"
    path.write_text("\n".join(lines) + "\n\n")
    fast = read_annotation(path, num_values=6)
    np.testing.assert_array_equal(fast.values, values)
    assert fast.lines.tolist() == [1, 2, 3, 4, 5] and fast.names[4] == "f4.png"
    # One bad line sends the table down the per-line path: the good lines are the same numbers.
    lines[2] = "f2.png 1 2 3"
    path.write_text("\n".join(lines) + "\n")
    slow = read_annotation(path, num_values=6, on_error="skip")
    np.testing.assert_array_equal(slow.values, values[[0, 1, 3, 4]])
    assert slow.bad == [(3, "f2.png", "expected 6 numbers after the name, found 3")]
    assert [e[0] for e in slow.entries()] == [1, 2, 3, 4, 5]
    with pytest.raises(InputFormatError, match=r"ann\.txt:3: expected 6 numbers"):
        read_annotation(path, num_values=6)


def test_a_binary_file_is_not_an_annotation(tmp_path):
    path = tmp_path / "ann.txt"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(InputFormatError, match="not a text file"):
        read_annotation(path, num_values=63)
