"""Config helpers shared by every stage: the user-facing error type and config composition."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Sequence

from omegaconf import DictConfig, OmegaConf

from mope.errors import ConfigError

#: The repository's Hydra config folder (``conf/``), next to the ``mope`` package.
CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def require(condition: bool, key: str, message: str) -> None:
    """Raises :class:`ConfigError` for ``key`` unless ``condition`` holds.

    Args:
        condition: what must be true of the value.
        key: the dotted config key, as a user would type it on the command line.
        message: what is wrong and what to do.
    """
    if not condition:
        raise ConfigError(f"config key `{key}`: {message}")


def check_choice(value: Any, choices: Iterable[str], key: str) -> str:
    """Returns ``value`` if it is one of ``choices``, else raises a :class:`ConfigError` listing them."""
    choices = sorted(choices)
    if value not in choices:
        raise ConfigError(
            f"config key `{key}`: unknown value {value!r}; valid choices are {', '.join(choices)}"
        )
    return value


def protocol_name(cfg: Any, default: str | None = "heldout") -> str | None:
    """The evaluation protocol of a composed config (``protocol.name``: ``conf/protocol/``), or
    ``default`` for a config without one."""
    return str(cfg.protocol.name) if cfg.get("protocol") else default


def to_container(cfg: Any) -> Any:
    """Returns a plain (picklable, resolved) Python container for an OmegaConf node."""
    if isinstance(cfg, DictConfig) or OmegaConf.is_config(cfg):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg


def compose(overrides: Sequence[str] = (), config_name: str = "config") -> DictConfig:
    """Composes the project's config as ``train.py`` would, for tests and notebooks.

    Args:
        overrides: Hydra override strings, e.g. ``["env=highway", "scenario=roundabout"]``.
        config_name: the primary config file in ``conf/``.

    Returns:
        The composed config (with the ``hydra`` node, so interpolations on it resolve).
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from mope.schema import register_schemas

    register_schemas()

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return hydra_compose(config_name=config_name, overrides=list(overrides), return_hydra_config=True)
