"""Default locations: raw datasets under $HANDBENCH_DATA, prepared stores under $HANDBENCH_HOME."""

from __future__ import annotations

import os
from pathlib import Path


def handbench_home() -> Path:
    """$HANDBENCH_HOME, default ``~/handbench``: prepared stores, models, reports."""
    return Path(os.environ.get("HANDBENCH_HOME", Path.home() / "handbench")).expanduser()


def data_root() -> Path:
    """$HANDBENCH_DATA, default ``~/handbench/data``: one folder per raw dataset."""
    default = handbench_home() / "data"
    return Path(os.environ.get("HANDBENCH_DATA", default)).expanduser()


def default_raw_dir(dataset: str) -> Path:
    """Where ``handbench prepare DATASET`` looks without ``--root``."""
    return data_root() / dataset


def default_store(dataset: str, split: str) -> Path:
    """Where ``handbench prepare DATASET`` writes without ``--out``: one store per split."""
    return handbench_home() / "prepared" / f"{dataset}-{split}.zarr"


def predictions_dir() -> Path:
    """Where ``handbench predict`` writes without ``--out``: one folder per model."""
    return handbench_home() / "predictions"


def default_predictions(model_dir, store) -> Path:
    """``handbench predict``'s default output: ``$HANDBENCH_HOME/predictions/<model>/<store>.txt``,
    ``<model>`` the model folder's name and ``<store>`` the store's without ``.zarr``
    (``models/respel`` on ``hands2017-test.zarr`` -> ``predictions/respel/hands2017-test.txt``)."""
    store_name = Path(store).expanduser().resolve().name
    store_name = store_name[: -len(".zarr")] if store_name.endswith(".zarr") else store_name
    return predictions_dir() / Path(model_dir).expanduser().resolve().name / f"{store_name}.txt"
