import shutil

import pytest
from hydra import initialize_config_dir
from hydra._internal.config_loader_impl import ConfigLoaderImpl
from hydra._internal.hydra import Hydra
from hydra.core.global_hydra import GlobalHydra
from hydra.types import RunMode
from omegaconf import OmegaConf

from pipeline import composecache
from pipeline.config import PROJECT_ROOT


@pytest.fixture
def conf(tmp_path, monkeypatch):
    """A copy of conf/ and a cache directory, with the cache installed for this test only."""
    monkeypatch.setattr(ConfigLoaderImpl, "load_configuration", ConfigLoaderImpl.load_configuration)
    monkeypatch.setattr(Hydra, "get_mode", Hydra.get_mode)
    composecache.install(tmp_path / "cache")
    shutil.copytree(PROJECT_ROOT / "conf", tmp_path / "conf")
    return tmp_path / "conf"


def _compose(conf, overrides=("experiment=smoke",)):
    with initialize_config_dir(str(conf), version_base="1.3"):
        loader = GlobalHydra.instance().hydra.config_loader
        return loader.load_configuration("config", list(overrides), RunMode.RUN)


def _uncomposable(*args, **kwargs):
    raise AssertionError("composed again: the cache missed")


def _failing(*args, **kwargs):
    pytest.fail("composed again: the cache missed")  # not an Exception: Hydra.get_mode lets it through


def test_an_unchanged_composition_is_served_from_the_cache_as_hydra_composed_it(conf, monkeypatch):
    first = _compose(conf)
    monkeypatch.setattr(ConfigLoaderImpl, "_load_configuration_impl", _uncomposable)
    again = _compose(conf)
    assert OmegaConf.to_yaml(again) == OmegaConf.to_yaml(first)
    assert OmegaConf.is_struct(again) and not OmegaConf.is_readonly(again.hydra)
    assert again.hydra.runtime.choices.fidelity == "smoke"
    again.relay_explorer.dt = 0.5  # callers may change what they get, never the cache
    assert _compose(conf).relay_explorer.dt == first.relay_explorer.dt


def test_an_edited_config_file_other_overrides_or_env_copy_compose_again(conf, monkeypatch):
    first = _compose(conf)
    smoke = conf / "relay_explorer" / "smoke.yaml"
    smoke.write_text(smoke.read_text().replace("\ndt: 0.02\n", "\ndt: 0.125\n"))
    assert _compose(conf).relay_explorer.dt == 0.125 != first.relay_explorer.dt
    assert _compose(conf, ["experiment=smoke", "seed=3"]).seed == 3
    with initialize_config_dir(str(conf), version_base="1.3"):
        calls = []
        loader = GlobalHydra.instance().hydra.config_loader
        real = ConfigLoaderImpl._load_configuration_impl
        monkeypatch.setattr(ConfigLoaderImpl, "_load_configuration_impl",
                            lambda *a, **k: calls.append(1) or real(*a, **k))
        over = ["experiment=smoke", "hydra.job.env_copy=[DWELL_TEST_VAR]"]
        monkeypatch.setenv("DWELL_TEST_VAR", "a")
        assert loader.load_configuration("config", over, RunMode.RUN).hydra.job.env_set.DWELL_TEST_VAR == "a"
        monkeypatch.setenv("DWELL_TEST_VAR", "b")
        assert loader.load_configuration("config", over, RunMode.RUN).hydra.job.env_set.DWELL_TEST_VAR == "b"
        assert len(calls) == 2


def test_hydras_mode_probe_reads_back_the_mode_alone(conf, monkeypatch):
    with initialize_config_dir(str(conf), version_base="1.3"):
        hydra = GlobalHydra.instance().hydra
        multirun = ["experiment=smoke", "hydra.mode=MULTIRUN"]
        assert hydra.get_mode("config", ["experiment=smoke"]) is None  # composed and kept
        assert hydra.get_mode("config", multirun) == RunMode.MULTIRUN
        # pytest.fail: get_mode turns an Exception into None, the mode of the smoke preset
        monkeypatch.setattr(ConfigLoaderImpl, "_load_configuration_impl", _failing)
        monkeypatch.setattr(composecache, "load", lambda entry: pytest.fail("read the whole config back"))
        assert hydra.get_mode("config", ["experiment=smoke"]) is None
        assert hydra.get_mode("config", multirun) == RunMode.MULTIRUN
