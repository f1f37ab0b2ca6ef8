"""Hydra's YAML and config copies made cheap (pipeline.hydrafast) give what Hydra's own
code gives: the same documents and the same trees."""

import copy
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, ListConfig, OmegaConf, _utils, open_dict

from pipeline import hydrafast

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", params=["smoke", "paper"])
def composed(request):
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=[f"experiment={request.param}", "+quoted='1e3'"],
                       return_hydra_config=True)


def _dump(container, dumper):
    return yaml.dump(container, default_flow_style=False, allow_unicode=True, sort_keys=False, Dumper=dumper)


def test_the_c_emitter_writes_the_same_job_config_and_documents_that_load_back_the_same(composed):
    dumper = hydrafast.yaml_dumper()
    if dumper is None:
        pytest.skip("PyYAML without libyaml")
    python = _utils.get_omega_conf_dumper()  # OmegaConf's own (install() patches another name)
    whole = OmegaConf.to_container(composed, enum_to_str=True)
    assert yaml.safe_load(_dump(whole, dumper)) == yaml.safe_load(_dump(whole, python))
    job = {k: v for k, v in whole.items() if k != "hydra"}
    assert _dump(job, dumper) == _dump(job, python)  # --cfg job: the same bytes
    assert "quoted: '1e3'" in _dump(job, dumper)  # a string that reads as a float stays a string


def test_a_copy_is_an_equal_independent_tree_and_a_node_copy_keeps_its_parent(composed, monkeypatch):
    for cls in (DictConfig, ListConfig):  # the patches are undone after the test
        monkeypatch.setattr(cls, "__deepcopy__", cls.__deepcopy__)
    hydrafast.install()
    assert getattr(type(composed).__deepcopy__, "fast", False)
    root = copy.deepcopy(composed)
    tree = OmegaConf.to_container  # unresolved: ${now:...} resolves per tree
    assert tree(root) == tree(composed) and root is not composed and root._get_parent() is None
    assert OmegaConf.is_struct(root.hydra) == OmegaConf.is_struct(composed.hydra)
    with open_dict(root):
        root.seed = 12345
    assert composed.seed != 12345
    node = copy.deepcopy(composed.relay_explorer)
    assert tree(node) == tree(composed.relay_explorer) and node._get_parent() is composed  # OmegaConf's rule
    assert composed.relay_explorer._get_parent() is composed
    assert OmegaConf.to_container(node, resolve=True) == OmegaConf.to_container(composed.relay_explorer,
                                                                                resolve=True)


def test_a_copy_of_hydras_masked_node_is_the_masked_tree_alone_as_omegaconf_copies_it(composed, monkeypatch):
    for cls in (DictConfig, ListConfig):
        monkeypatch.setattr(cls, "__deepcopy__", cls.__deepcopy__)
    hydrafast.install()
    masked = OmegaConf.masked_copy(composed, "hydra")  # what HydraConfig.set_config keeps
    masked.hydra._set_parent(composed)  # its node hangs from the whole config
    clone = copy.deepcopy(masked)
    assert OmegaConf.to_container(clone) == OmegaConf.to_container(masked)
    assert clone.hydra._get_parent() is clone  # OmegaConf's rule: not a copy of the whole config
    assert masked.hydra._get_parent() is composed  # the original is left as it was
    assert clone._get_parent() is None and clone.hydra.job.name == composed.hydra.job.name
