"""The preset names live once (core/presets.py); params, the CLI and the field metadata agree."""

from __future__ import annotations

import argparse

import pytest

from atlasseg.core.cli.main import build_parser
from atlasseg.core.errors import ConfigError
from atlasseg.core.presets import DEFAULT_PRESET, PRESET_NAMES
from atlasseg.core.runs.params import PRESETS, SegmentParams, field_help, preset_params


def test_params_presets_are_the_one_list():
    assert tuple(PRESETS) == PRESET_NAMES
    assert DEFAULT_PRESET == PRESET_NAMES[0] == SegmentParams().preset
    for name in PRESET_NAMES:
        assert preset_params(name).preset == name
    assert field_help(SegmentParams)["preset"]["choices"] == PRESET_NAMES
    with pytest.raises(ConfigError, match="choose from " + ", ".join(PRESET_NAMES)):
        preset_params("nope")


def _preset_choices(parser: argparse.ArgumentParser) -> dict[str, tuple]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = {}
    for name, p in sub.choices.items():
        for action in p._actions:
            if "--preset" in action.option_strings:
                out[name] = tuple(action.choices)
    return out


def test_cli_preset_choices_are_the_one_list():
    choices = _preset_choices(build_parser())
    assert {"segment", "batch"} <= set(choices)
    assert all(c == PRESET_NAMES for c in choices.values()), choices
