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
  instead, about 3x faster, keeping OmegaConf's rules: the copy of a node has the
  original's parent, and every node below it has its copied container as parent, also
  one whose original parent lies elsewhere (``HydraConfig`` hangs Hydra's node, under a
  masked copy, from the whole config: pickle would drag a copy of the whole config
  along). The same tree, in the representation the compose cache already stores Hydra's
  config in. Anything pickle cannot take falls back to the deep copy.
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


def _strays(node: Any) -> list[tuple[tuple[Any, ...], Any]]:
    """(path below ``node``, child) of every node under ``node`` whose parent is not the
    container holding it."""
    found = []
    todo: list[tuple[Any, Any]] = [(None, node)]  # (where: (key, where of its container) or None, container)
    while todo:
        where, container = todo.pop()
        content = container.__dict__["_content"]
        if isinstance(content, dict):
            items: Any = content.items()
        elif isinstance(content, list):
            items = enumerate(content)
        else:  # None, missing or an interpolation
            continue
        for key, child in items:
            attrs = child.__dict__
            if attrs["_parent"] is not container:
                found.append(((key, where), child))
            if "_content" in attrs:
                todo.append(((key, where), child))
    return [(_path(where), child) for where, child in found]


def _path(where: Any) -> tuple[Any, ...]:
    keys = []
    while where is not None:
        key, where = where
        keys.append(key)
    return tuple(reversed(keys))


def _pickle_copier(deepcopy: Any) -> Any:
    def copy(self: Any, memo: dict[int, Any] | None = None) -> Any:
        if not memo:  # a copy of this node, not a part of a larger copy
            cut = [((), self), *_strays(self)]
            parents = [node.__dict__["_parent"] for _, node in cut]
            for _, node in cut:  # the tree below this node only
                node.__dict__["_parent"] = None
            try:
                clone = pickle.loads(pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL))
            except Exception:  # noqa: BLE001 - e.g. a structured config of a local class
                clone = None
            finally:
                for (_, node), parent in zip(cut, parents):
                    node.__dict__["_parent"] = parent
            if clone is not None:
                clone.__dict__["_parent"] = parents[0]  # as OmegaConf's copy: the same parent
                for path, _ in cut[1:]:  # and below it, the copied container
                    container = clone
                    for key in path[:-1]:
                        container = container.__dict__["_content"][key]
                    container.__dict__["_content"][path[-1]].__dict__["_parent"] = container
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
