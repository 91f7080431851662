import json

import pytest

from atlasseg.core.errors import ConfigError
from atlasseg.core.params import SegmentParams, paper_params, preset_params


def test_json_round_trip(tmp_path):
    params = SegmentParams(seed=7)
    path = tmp_path / "p.json"
    params.to_json(path)
    back = SegmentParams.from_json(path)
    assert back == params
    assert back.config_hash() == params.config_hash()


def test_partial_config_keeps_defaults(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"elastic": {"rounds": 2}, "seed": 3}))
    params = SegmentParams.from_json(path)
    assert params.elastic.rounds == 2
    assert params.seed == 3
    assert params.rigid == SegmentParams().rigid


@pytest.mark.parametrize(
    "config, key",
    [
        ({"bogus": 1}, "bogus"),
        ({"rigid": {"kmax_typo": 3}}, "rigid.kmax_typo"),
        ({"elastic": {"n_control": "many"}}, "elastic.n_control"),
        ({"rigid": 5}, "rigid"),
        ({"elastic_enabled": 1}, "elastic_enabled"),
    ],
)
def test_bad_config_names_the_key(tmp_path, config, key):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(config))
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        SegmentParams.from_json(path)


def test_not_json(tmp_path):
    path = tmp_path / "p.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        SegmentParams.from_json(path)


def test_presets():
    paper = paper_params()
    assert paper.elastic.kernel == "r2logr"
    assert paper.transfer.cleanup is False
    assert preset_params("default") == SegmentParams()
    with pytest.raises(ConfigError, match="unknown preset"):
        preset_params("nope")


def test_preset_key_in_config(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"preset": "paper", "seed": 2}))
    params = SegmentParams.from_json(path)
    assert params.elastic.kernel == "r2logr" and params.seed == 2


def test_seed_propagates():
    params = SegmentParams(seed=11).seeded()
    assert params.rigid.seed == 11 and params.elastic.seed == 11
