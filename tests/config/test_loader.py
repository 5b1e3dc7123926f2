"""The config loader checks and converts values against the schema's type hints, ``X | None`` included."""

import dataclasses
import typing

import pytest

from oaaformer.config import load_config
from oaaformer.config.schema import Config


def _dataclasses(cls):
    yield cls
    for hint in typing.get_type_hints(cls).values():
        if dataclasses.is_dataclass(hint):
            yield from _dataclasses(hint)


def test_every_config_dataclass_has_resolvable_hints():
    seen = list(_dataclasses(Config))
    assert len(seen) > 10
    for cls in seen:
        hints = typing.get_type_hints(cls)
        assert set(hints) == {f.name for f in dataclasses.fields(cls)}, cls.__name__


def test_optional_fields_are_converted_like_their_inner_type():
    cfg = load_config(
        "3dmatch", "train.max_iterations=5.0", "train.grad_clip=1", "backbone.neighbor_limits=[3.0, 4.0, 5.0, 6.0]"
    )
    assert cfg.train.max_iterations == 5 and type(cfg.train.max_iterations) is int
    assert cfg.train.grad_clip == 1.0 and type(cfg.train.grad_clip) is float
    assert cfg.backbone.neighbor_limits == [3, 4, 5, 6]
    assert all(type(v) is int for v in cfg.backbone.neighbor_limits)


def test_optional_fields_take_none():
    cfg = load_config("3dmatch", "train.max_iterations=null", "train.grad_clip=")
    assert cfg.train.max_iterations is None and cfg.train.grad_clip is None


@pytest.mark.parametrize(
    "override, message",
    [
        ("backbone.neighbor_limits=[1.5, 2, 3, 4]", "backbone.neighbor_limits expects an integer"),
        ("backbone.neighbor_limits=7", "backbone.neighbor_limits expects a list"),
        ("train.max_iterations=abc", "train.max_iterations expects an integer"),
        ("train.grad_clip=abc", "train.grad_clip expects a number"),
    ],
)
def test_optional_fields_refuse_values_of_the_wrong_type(override, message):
    with pytest.raises(ValueError, match=message):
        load_config("3dmatch", override)
