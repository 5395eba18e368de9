"""Every Python block of docs/ runs, in order per page, against small NYU-like stores where the
docs put them (~/handbench/prepared/nyu-{train,test}.zarr, HOME pointing at a temporary folder);
the estimator example of docs/estimators.md also works with `handbench train`, `predict` and
`evaluate` as a registered plug-in."""

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from handbench.cli import cli
from handbench.testing import make_fake_pointset
from handbench.testing.fakes import write_fake_store

DOCS = Path(__file__).resolve().parents[1] / "docs"
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
PAGES = sorted(p for p in DOCS.glob("*.md") if BLOCK.search(p.read_text(encoding="utf-8")))


def blocks(page: Path) -> list[str]:
    return BLOCK.findall(page.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A home with a 64-frame NYU-like training store (512 points) and a 1,000-frame test
    store (256 points), ids as NYU's (test/depth_1_0000001.png ...)."""
    home = tmp_path_factory.mktemp("home")
    prepared = home / "handbench" / "prepared"
    train = make_fake_pointset(frames=64, points=512, joints=36, seed=0, dataset="nyu")
    write_fake_store(train, prepared / "nyu-train.zarr")
    test = make_fake_pointset(frames=1000, points=256, joints=36, seed=1, dataset="nyu")
    test.frame_ids = np.array([f"test/depth_1_{i:07d}.png" for i in range(1, 1001)])
    write_fake_store(test, prepared / "nyu-test.zarr", split="test")
    return home


@pytest.fixture
def at_home(world, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(world))
    monkeypatch.delenv("HANDBENCH_HOME", raising=False)
    monkeypatch.delenv("HANDBENCH_DATA", raising=False)
    monkeypatch.chdir(tmp_path)
    return world


def test_the_docs_have_python_blocks():
    names = {p.name for p in PAGES}
    assert {"estimators.md", "evaluation.md", "store.md", "synthetic.md", "torch.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_python_block_runs(page, at_home, capsys):
    pytest.importorskip("torch")
    namespace = {"__name__": f"docs_{page.stem}"}
    for k, code in enumerate(blocks(page), 1):
        exec(compile(code, f"{page.name}, python block {k}", "exec"), namespace)
    if page.name == "torch.md":  # the loop trained and printed a mean error in mm
        printed = capsys.readouterr().out.split()
        assert float(printed[-1]) > 0


def test_the_estimator_example_works_with_every_command(at_home, tmp_path, monkeypatch):
    from handbench import estimators

    package = tmp_path / "plugin" / "my_package"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "estimator.py").write_text(blocks(DOCS / "estimators.md")[0])
    monkeypatch.syspath_prepend(str(tmp_path / "plugin"))
    # As the entry point of docs/estimators.md would register it.
    monkeypatch.setitem(estimators.BUILTINS, "nearest-pose", "my_package.estimator:NearestPose")
    prepared = at_home / "handbench" / "prepared"
    model = tmp_path / "model"
    runner = CliRunner()
    for args in (
        ["train", "--data", prepared / "nyu-train.zarr", "--estimator", "nearest-pose",
         "--out", model],
        ["predict", "--model", model, "--data", prepared / "nyu-test.zarr", "-q"],
    ):  # fmt: skip
        result = runner.invoke(cli, [str(a) for a in args], catch_exceptions=False)
        assert result.exit_code == 0, result.output
    pred = at_home / "handbench" / "predictions" / "model" / "nyu-test.txt"
    result = runner.invoke(cli, ["evaluate", "--pred", str(pred), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert doc["dataset"] == "nyu" and doc["layout"] == "nyu14" and doc["frames"] == 1000
    sys.modules.pop("my_package.estimator", None)
    sys.modules.pop("my_package", None)
