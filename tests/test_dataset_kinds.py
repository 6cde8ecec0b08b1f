"""Dataset differences live in one description per dataset (pipeline/settings/datasets.py): the sources, the
builders, the CLI's choices, the manifest schema's enum and the full sizes are read from it."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.commands.audit_labels import AUDITS
from pipeline.commands.summary import format_summary
from pipeline.prepare.sample_builder import build_cvfm_members, build_members, builder_for
from pipeline.prepare.sources import SOURCES, LayoutError, read_source, source_of
from pipeline.settings import datasets
from pipeline.settings.config import load_config
from pipeline.settings.datasets import (
    DATASETS,
    LAYOUTS,
    PREPARE_DATASETS,
    DatasetKind,
    UnknownDatasetError,
    dataset_kind,
)
from pipeline.settings.resources import SCHEMA_PATH
from pipeline.storage.manifest import manifest_schema
from pipeline.synth import WRITERS


def test_every_dataset_has_its_layout_config_and_readers():
    for name, kind in DATASETS.items():
        assert load_config(name)["dataset"] == name  # configs/<name>.yaml names itself
        assert source_of(name) is SOURCES[kind.layout]
    assert set(LAYOUTS) == set(SOURCES) == set(WRITERS) == set(AUDITS)
    assert builder_for("cvfm") is build_cvfm_members
    assert builder_for("vigor") is builder_for("dressd") is build_members


def test_published_schema_enum_and_cli_choices_follow_the_descriptions():
    published = json.loads(SCHEMA_PATH.read_text())["properties"]["dataset"]["enum"]
    assert published == manifest_schema()["properties"]["dataset"]["enum"] == list(DATASETS)
    prepare_help = CliRunner().invoke(main, ["prepare", "--help"]).output
    assert f"[{'|'.join(PREPARE_DATASETS)}]" in prepare_help and "cvfm" not in PREPARE_DATASETS
    for command in ("synth", "audit-labels"):
        assert f"[{'|'.join(LAYOUTS)}]" in CliRunner().invoke(main, [command, "--help"]).output


def test_unknown_names_are_errors_that_name_them(monkeypatch, tmp_path):
    with pytest.raises(UnknownDatasetError, match=r"unknown dataset 'vigr'; known: vigor, dressd, cvfm"):
        dataset_kind("vigr")
    with pytest.raises(UnknownDatasetError, match="'vigr'"):
        builder_for("vigr")
    monkeypatch.setitem(DATASETS, "kitti", DatasetKind("kitti", "kitti", "prepare"))
    with pytest.raises(LayoutError, match=r"dataset 'kitti' reads the 'kitti' layout, which has no source"):
        read_source("kitti", str(tmp_path), load_config("vigor"))


def test_a_new_dataset_is_one_description(monkeypatch):
    """A second correspondence dataset over the DReSS-D layout: its builder, its source and the summary's
    full-size estimate come from its row alone."""
    monkeypatch.setitem(datasets.DATASETS, "cvfm_hard", DatasetKind(
        "cvfm_hard", "dressd", "build-cvfm", 1_000, "the {n} hard pairs", correspondence=True))
    assert builder_for("cvfm_hard") is build_cvfm_members
    assert source_of("cvfm_hard") is SOURCES["dressd"]

    class Result:
        counts = {"written": 2, "quarantined": 0, "input": 2}
        by_reason: dict = {}
        info = {"storage": {"bytes_per_sample_by_stage": {"images": 2_000_000.0}}}
        seconds, startup_seconds, shards_done, shards_kept, bytes_written, manifest_path = 1.0, 0.0, 1, 0, 4e6, ""

    summary = format_summary(Result(), "cvfm_hard")
    assert "and for the 1,000 hard pairs:" in summary and "~2.0 GB" in summary
    assert "for" not in format_summary(Result(), "dressd").split("storage per sample")[1].splitlines()[0]
