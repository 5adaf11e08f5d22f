"""Config base: JSON round trip, dotted overrides with type checks, read tracking."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from dexvla.fields import Config, all_fields, apply_override, from_dict, to_dict, track_reads


@dataclass
class Inner(Config):
    size: int = 3
    name: str = "a"
    scale: float | None = None


@dataclass
class Special(Inner):
    size: int = 5
    extra: list[int] = field(default_factory=lambda: [1, 2])


@dataclass
class Outer(Config):
    lr: float = 1e-3
    flag: bool = False
    tags: list[str] = field(default_factory=list)
    inner: Inner = field(default_factory=Special)


def test_round_trip_keeps_values_and_subclass():
    cfg = Outer(lr=0.5, tags=["x"], inner=Special(size=9, scale=2.0))
    data = to_dict(cfg)
    assert data == {"lr": 0.5, "flag": False, "tags": ["x"],
                    "inner": {"size": 9, "name": "a", "scale": 2.0, "extra": [1, 2]}}
    back = from_dict(Outer, data)
    assert back == cfg and type(back.inner) is Special


@pytest.mark.parametrize("data, message", [
    ({"nope": 1}, "config.nope: unknown field"),
    ({"inner": {"bogus": 1}}, "config.inner.bogus: unknown field"),
    ({"lr": "fast"}, "config.lr: expected a number"),
    ({"flag": 1}, "config.flag: expected true or false"),
    ({"inner": {"size": 2.5}}, "config.inner.size: expected an integer"),
    ({"tags": "x"}, "config.tags: expected a list"),
    ({"inner": 3}, "config.inner: expected an object"),
])
def test_from_dict_rejects_bad_input(data, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        from_dict(Outer, data)


def test_overrides_parse_and_check():
    cfg = Outer()
    apply_override(cfg, "lr=2e-4")
    apply_override(cfg, "flag=true")
    apply_override(cfg, "tags=[\"a\", \"b\"]")
    apply_override(cfg, "inner.name=123")  # a string field keeps the text
    apply_override(cfg, "inner.scale=null")
    apply_override(cfg, "inner.extra=[4]")
    assert (cfg.lr, cfg.flag, cfg.tags, cfg.inner.name, cfg.inner.scale, cfg.inner.extra) == \
        (2e-4, True, ["a", "b"], "123", None, [4])
    for bad, msg in [("lr", "expected dotted.path=value"), ("inner.size=x", "expected an integer"),
                     ("inner.nope=1", "unknown field 'nope'"), ("lr.x=1", "lr is not a config section"),
                     ("inner=3", "is a section")]:
        with pytest.raises(ValueError, match=msg):
            apply_override(cfg, bad)


def test_track_reads_and_all_fields():
    cfg = Outer()
    with track_reads() as reads:
        _ = cfg.lr, cfg.inner.size
        to_dict(cfg)  # serializing is not a use
    assert reads == {("Outer", "lr"), ("Outer", "inner"), ("Special", "size")}
    paths = {p for p, _, _ in all_fields(Outer)}
    assert paths == {"lr", "flag", "tags", "inner.size", "inner.name", "inner.scale", "inner.extra"}
    owners = {p: (o, n) for p, o, n in all_fields(Outer)}
    assert owners["inner.size"] == ("Special", "size") and owners["inner.name"] == ("Inner", "name")
