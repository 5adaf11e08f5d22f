"""The published JSON Schema of meta.json (dexvla/data/meta.schema.json) and the reader agree: the same fields
with the same defaults, what the writer writes passes both, and each malformed file fails both."""

from __future__ import annotations

import dataclasses
import json
import re

import jsonschema
import pytest

from dexvla.cli import main
from dexvla.data.errors import DexdataError
from dexvla.data.meaning import ACTION_MEANINGS
from dexvla.data.meta import (CAMERA_FIELDS, CAMERA_REQUIRED, SCHEMA_FILE, VIDEO_FIELDS, CameraSpec, DatasetMeta,
                              VideoSettings)

from .helpers import make_dataset

SCHEMA = json.loads(SCHEMA_FILE.read_text())
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)


def defaults(cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def test_the_schema_is_a_valid_json_schema_with_the_readers_fields_and_defaults():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    top = SCHEMA["properties"]
    written = set(DatasetMeta(fps=10, cameras=[]).to_json())
    assert set(top) == written, set(top) ^ written
    for name, default in defaults(DatasetMeta).items():
        if name in top:
            assert top[name].get("default") == default, name
    cam = top["cameras"]["items"]
    assert set(cam["properties"]) == set(CAMERA_FIELDS) == {f.name for f in dataclasses.fields(CameraSpec)}
    assert cam["required"] == list(CAMERA_REQUIRED)
    for name, default in defaults(CameraSpec).items():
        if name != "key":
            assert cam["properties"][name]["default"] == default, name
    video = top["video"]["properties"]
    assert set(video) == set(VIDEO_FIELDS) == {f.name for f in dataclasses.fields(VideoSettings)}
    assert {k: v["default"] for k, v in video.items()} == defaults(VideoSettings)
    assert top["action_meaning"]["enum"] == list(ACTION_MEANINGS)


def test_what_the_writer_writes_passes_the_schema(tmp_path):
    root = make_dataset(tmp_path / "ds", episodes=1, length=3, size=(16, 16), depth=True)
    VALIDATOR.validate(json.loads((root / "meta.json").read_text()))
    VALIDATOR.validate(DatasetMeta(fps=80, cameras=[CameraSpec("front", 96, 128)], state_names=["a", "b"],
                                   action_meaning="command", non_delta_dims=[1]).to_json())


GOOD = {"fps": 30, "cameras": [{"name": "front", "height": 32, "width": 48}], "state_dim": 3}
BAD = {
    "cameras as names": ({"cameras": ["front"]}, "cameras[0] must be an object"),
    "a guessed size field": ({"cameras": [{"name": "front", "size": [32, 48]}]}, "cameras[0]: unknown field 'size'"),
    "no width": ({"cameras": [{"name": "front", "height": 32}]}, "cameras[0]: missing 'width'"),
    "height as text": ({"cameras": [{"name": "front", "height": "32", "width": 48}]},
                       "cameras[0].height must be an integer"),
    "no fps": ({"fps": None}, "fps must be a positive number"),
    "an unknown meaning": ({"action_meaning": "velocity"}, "action_meaning must be one of"),
    "non_delta_dims as a number": ({"non_delta_dims": 2}, "non_delta_dims must be a list"),
    "a negative dim": ({"state_dim": -1}, "state_dim must be a non-negative integer"),
    "a video setting of another encoder": ({"video": {"bitrate": 5}}, "video: unknown field 'bitrate'"),
    "a camera name ending in _depth": ({"cameras": [{"name": "front_depth", "height": 8, "width": 8}]},
                                      "names may not end in '_depth'"),
}


def test_a_good_file_passes_both():
    VALIDATOR.validate(GOOD)
    assert DatasetMeta.from_json(GOOD).cameras[0].key == "images_1"


@pytest.mark.parametrize("case", sorted(BAD))
def test_each_malformed_file_fails_both_and_the_reader_names_the_field(case):
    change, message = BAD[case]
    data = {**GOOD, **change}
    assert not VALIDATOR.is_valid(data), case
    with pytest.raises(DexdataError, match=re.escape(message)) as e:
        DatasetMeta.from_json(data)
    assert str(e.value).startswith("meta.json: ")


def test_the_command_prints_the_schema_and_its_path(capsys):
    assert main(["data", "schema"]) == 0
    assert json.loads(capsys.readouterr().out) == SCHEMA
    assert main(["data", "schema", "--path"]) == 0
    assert capsys.readouterr().out.strip() == str(SCHEMA_FILE)
