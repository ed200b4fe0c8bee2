"""A name, a JSON path or a config gives one :class:`SpiderConfig` (:func:`spider_jax.config.config_from_name`),
the resolver of ``--config`` / ``--model`` in the matchers, the benchmark and the export tool."""

from __future__ import annotations

import pytest

from spider_jax.config import MICRO_MODEL, MODEL_NAMES, NAME_ALIASES, SpiderConfig, config_from_name

from .conftest import DATA


@pytest.mark.parametrize("name", [None, "released", "full", SpiderConfig()])
def test_released_model_under_each_name(name):
    assert config_from_name(name) == SpiderConfig()


@pytest.mark.parametrize("name", ["micro", "tiny", MICRO_MODEL])
def test_micro_widths_under_each_name(name):
    assert config_from_name(name) is MICRO_MODEL


def test_fixture_and_config_json_paths(tmp_path):
    assert config_from_name(DATA / "micro.json") == MICRO_MODEL
    assert config_from_name(str(DATA / "micro.json")) == MICRO_MODEL
    path = tmp_path / "cfg.json"
    path.write_text(SpiderConfig(enc_depth=3).to_json())
    assert config_from_name(str(path)) == SpiderConfig(enc_depth=3)


def test_unknown_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown model 'huge'") as err:
        config_from_name("huge")
    assert all(n in str(err.value) for n in (*MODEL_NAMES, *NAME_ALIASES))
