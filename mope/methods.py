"""Every continual method by its config name, built from ``conf/method/<name>.yaml``.

A method is one class (the hooks of :class:`~mope.cl_baselines.base.Method`) and one YAML file in
``conf/method/`` whose ``_target_`` names that class; the YAML's keys are the class's keyword
options, and the options every method shares come from ``conf/method/common/imitation.yaml``.
Nothing else registers it: :func:`method_classes` reads the ``_target_`` of each YAML file, so a
new file is a new ``method=<name>`` choice here and on the command line.

The baselines live in :mod:`mope.cl_baselines`; MoPE's own method is :mod:`mope.mope_method`.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from hydra.utils import get_class
from omegaconf import OmegaConf

from mope.config import CONF_DIR, check_choice
from mope.errors import ConfigError

#: The folder whose YAML files define the methods.
METHOD_DIR = CONF_DIR / "method"


@lru_cache(maxsize=1)
def method_classes() -> dict[str, type]:
    """``{name: class}`` for every ``conf/method/<name>.yaml`` (from its ``_target_``)."""
    classes: dict[str, type] = {}
    for path in sorted(METHOD_DIR.glob("*.yaml")):
        target = OmegaConf.load(path).get("_target_")
        if not target:
            raise ConfigError(f"{path}: a method config needs `_target_: <module>.<Class>`")
        classes[path.stem] = get_class(str(target))
    return classes


def make_method(name: str, policy: str | None = None, **cfg: Any):
    """Builds the method ``name`` with the class defaults and the options ``cfg`` (for tests and
    scripts; a run builds it from the composed config, as ``hydra.utils.instantiate(cfg.method)``).

    Args:
        name: a file stem of ``conf/method/`` (``mope``, ``pen``, ``er``…).
        policy: the ``conf/policy`` network it trains (default: the method's own).
        **cfg: the method's keyword options (see its class).
    """
    cls = method_classes()[check_choice(name, method_classes(), "method.name")]
    return cls(name=name, policy=policy, **cfg)


__all__ = ["METHOD_DIR", "make_method", "method_classes"]
