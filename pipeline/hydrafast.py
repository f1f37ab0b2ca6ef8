"""Two per-run costs of Hydra made cheap, leaving what Hydra does unchanged (start-up,
issue 13). :func:`install` patches them in the ``dwell`` process only.

- **YAML.** Every run writes ``.hydra/config.yaml``, ``hydra.yaml`` and ``overrides.yaml``,
  and ``--cfg`` prints, through ``OmegaConf.to_yaml``, whose pure-Python emitter takes
  0.1-0.2 s for our config tree. :func:`yaml_dumper` is OmegaConf's dumper (its
  representers: strings that read as bool/int/float stay quoted) on libyaml's C emitter,
  3-10x faster. The documents load back to the same values; only the folding of a long
  double-quoted string across lines may differ (the job config has none: ``--cfg job``
  prints the same bytes).
- **Copies.** ``run_job`` copies the composed config four times (the job's config, Hydra's
  node twice in ``HydraConfig.set_config``, Hydra's config); ``copy.deepcopy`` walks the
  tree node by node. A container is copied by a pickle round trip of the tree below it
  instead, about 3x faster, keeping OmegaConf's rule that the copy of a node has the
  original's parent: the same tree, in the representation the compose cache already
  stores Hydra's config in. Anything pickle cannot take falls back to the deep copy.
"""

from __future__ import annotations

import pickle
from typing import Any


def yaml_dumper() -> type | None:
    """OmegaConf's dumper on libyaml's C emitter; None without libyaml."""
    import yaml
    from omegaconf import _utils

    if not getattr(yaml, "__with_libyaml__", False):
        return None

    class OmegaConfCDumper(yaml.CDumper):  # type: ignore[misc, name-defined]
        pass

    OmegaConfCDumper.add_representer(str, _utils.OmegaConfDumper.str_representer)
    return OmegaConfCDumper


def _pickle_copier(deepcopy: Any) -> Any:
    def copy(self: Any, memo: dict[int, Any] | None = None) -> Any:
        if not memo:  # a copy of this node, not a part of a larger copy
            parent = self.__dict__["_parent"]
            self.__dict__["_parent"] = None  # the tree below this node only
            try:
                clone = pickle.loads(pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL))
            except Exception:  # noqa: BLE001 - e.g. a structured config of a local class
                clone = None
            finally:
                self.__dict__["_parent"] = parent
            if clone is not None:
                clone.__dict__["_parent"] = parent  # as OmegaConf's copy: the same parent
                return clone
        return deepcopy(self, {} if memo is None else memo)

    copy.fast = True  # type: ignore[attr-defined]
    return copy


def install() -> None:
    """Patch OmegaConf's YAML emitter and container copies (idempotent)."""
    from omegaconf import DictConfig, ListConfig, omegaconf

    if not getattr(omegaconf.get_omega_conf_dumper, "fast", False) and (dumper := yaml_dumper()):
        def get_dumper() -> Any:
            return dumper

        get_dumper.fast = True  # type: ignore[attr-defined]
        omegaconf.get_omega_conf_dumper = get_dumper  # type: ignore[attr-defined]
    for cls in (DictConfig, ListConfig):
        if not getattr(cls.__deepcopy__, "fast", False):
            cls.__deepcopy__ = _pickle_copier(cls.__deepcopy__)  # type: ignore[method-assign]
