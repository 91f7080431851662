import json

import pytest

from atlasseg.core.errors import ConfigError
from atlasseg.core.runs.params import SegmentParams, paper_params, preset_params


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


@pytest.mark.parametrize(
    "config, key",
    [
        ({"elastic": {"rounds": 0}}, "rounds"),
        ({"elastic": {"kernel": "gauss"}}, "kernel"),
        ({"elastic": {"matching": {"samples": 2}}}, "matching.samples"),
        ({"elastic": {"matching": {"bogus": 1}}}, "elastic.matching.bogus"),
        ({"elastic": {"matching": 3}}, "elastic.matching"),
        ({"transfer": {"k": 0}}, "k must be"),
        ({"transfer": {"absent": {"min_coverage": 2.0}}}, "absent.min_coverage"),
        ({"transfer": {"cutoff": {"mad_factor": "x"}}}, "transfer.cutoff.mad_factor"),
        ({"transfer": {"exclude_labels": "mandible"}}, "transfer.exclude_labels"),
    ],
)
def test_every_bad_value_is_a_config_error_naming_key_and_file(tmp_path, config, key):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(config))
    with pytest.raises(ConfigError) as info:
        SegmentParams.from_json(path)
    assert key in str(info.value) and str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_nested_sections_round_trip(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(
        json.dumps(
            {
                "elastic": {"matching": {"samples": 5000, "mad_factor": 3}},
                "transfer": {"exclude_labels": ["mandible", 24], "inner": {"enabled": False}},
            }
        )
    )
    params = SegmentParams.from_json(path)
    assert params.elastic.matching.samples == 5000
    assert params.elastic.matching.mad_factor == 3.0  # an int is a valid float
    assert params.elastic.matching.normal_passes == 2  # the rest keeps its default
    assert params.transfer.exclude_labels == ("mandible", 24)
    assert params.transfer.inner.enabled is False
    out = tmp_path / "back.json"
    params.to_json(out)
    assert SegmentParams.from_json(out) == params
    assert params.config_hash() != SegmentParams().config_hash()


def test_field_help_comes_from_metadata():
    from atlasseg.core.runs.params import field_help, get_param

    help_ = field_help(SegmentParams)
    params = SegmentParams()
    for key, info in help_.items():
        assert get_param(params, key) == info["default"]
        if key.startswith(("elastic.", "transfer.")) or "." not in key:
            assert info["help"], key  # every elastic/transfer/general field is documented
    assert "elastic.matching.samples" in help_ and help_["elastic.matching.samples"]["unit"]
    assert help_["elastic.kernel"]["choices"] == ("r", "r2logr")
    assert help_["preset"]["choices"] == ("default", "paper", "fast")
    assert "transfer.absent.min_coverage" in help_


def test_landmark_refinement_is_a_strict_config_section(tmp_path):
    # `landmarks` holds the refinement's parameters: reachable from JSON, unknown keys and
    # bad values are one-line errors naming the key, and the CLI's transfer uses them
    import json

    from atlasseg.core.errors import ConfigError
    from atlasseg.core.runs.params import SegmentParams

    p = SegmentParams.from_dict({"landmarks": {"radius": 0.2, "enabled": False}})
    assert p.landmarks.radius == 0.2 and not p.landmarks.enabled
    assert SegmentParams.from_dict(json.loads(p.to_json())).landmarks == p.landmarks
    with pytest.raises(ConfigError, match=r"landmarks.nope"):
        SegmentParams.from_dict({"landmarks": {"nope": 1}})
    with pytest.raises(ConfigError, match="radius"):
        SegmentParams.from_dict({"landmarks": {"radius": -1.0}})
