"""Typed schemas of the stage sections of the config, registered in Hydra's ConfigStore and
checked once at start-up (:func:`check_sections`).

Each section a stage reads (``continual``, ``expert``, ``dataset``, ``expert_eval``,
``expert_select``, ``case_generalization``, ``demo``) has a dataclass here listing every key it may
hold and its type. ``mope.run.run`` checks the composed config against them before any stage starts,
so an unknown key (``+continual.step_per_task=10``, a typo that would otherwise run the defaults) or a
value of the wrong type fails at once, as a :class:`~mope.errors.ConfigError` naming the key. The
defaults live in the YAML files (``conf/``), not here: the dataclasses only say which keys exist and
what they hold; the stages' own checks still judge the values (ranges, choices, files).

:func:`register_schemas` stores each schema in Hydra's ConfigStore as ``schema/<section>`` (``train.py``
and :func:`mope.config.compose` call it), and :func:`check_section` reads the schema from there, so the
ConfigStore is the one registry of what a section may hold. A config of your own can also put a
schema under its section, to have Hydra check it while composing::

    defaults:
      - /schema/continual@continual
      - _self_
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from mope.errors import ConfigError


# ------------------------------------------------------------------------------------- sections
@dataclass
class DemoSchema:
    scenarios: List[str] = field(default_factory=list)
    episodes: int = 1
    max_steps: int = 400


@dataclass
class ExpertEvalSchema:
    policy: Optional[str] = None
    episodes: int = 100
    offset: int = 0
    num_workers: int = 0
    write_eval_json: bool = True


@dataclass
class ExpertSelectSchema:
    candidates: int = 4
    files: Optional[List[str]] = None
    select_episodes: int = 100
    report_episodes: int = 100
    num_workers: int = 0
    ship: bool = True


@dataclass
class ContinualEvalSchema:
    episodes: int = 20
    final_episodes: Optional[int] = None
    offset: int = 0
    num_workers: int = 0
    scenarios: Optional[List[str]] = None
    initial: bool = True


@dataclass
class ContinualValidationSchema:
    fraction: float = 0.0
    every: int = 500
    tasks: str = "current"
    keep_best: bool = False


@dataclass
class ContinualDaggerSchema:
    rounds: int = 0
    episodes: int = 20
    steps: int = 2000


@dataclass
class ContinualSchema:
    steps_per_task: int = 20000
    batch_size: int = 512
    lr: float = 1e-3
    lr_schedule: str = "cosine"
    lr_final_ratio: float = 0.01
    weight_decay: float = 0.0
    grad_clip: Optional[float] = None
    ema_decay: Optional[float] = None
    log_every: int = 100
    trained_from: Optional[str] = None
    out_dir: Optional[str] = None
    progress: bool = True
    validation: ContinualValidationSchema = field(default_factory=ContinualValidationSchema)
    dagger: ContinualDaggerSchema = field(default_factory=ContinualDaggerSchema)
    eval: ContinualEvalSchema = field(default_factory=ContinualEvalSchema)


@dataclass
class ExpertLrSchema:
    actor: float = 3e-4
    critic: float = 3e-4
    alpha: float = 3e-4


@dataclass
class ExpertEvalEverySchema:
    every_frames: int = 10000
    episodes: int = 10
    keep_snapshots: bool = True
    ema: bool = True


@dataclass
class DemonstrationsSchema:
    episodes: int = 0
    bc_weight: float = 0.0
    source: str = "scripted"
    bc_decay_updates: int = 0
    bc_scale: str = "fixed"
    bc_target: str = "demonstrator"
    ratio: float = 0.0
    policy: Optional[str] = None
    successful_only: bool = False
    # GapAcceptance's fields to change (checked by mope.envs.yielding.GapAcceptance.from_config).
    gap_acceptance: Dict[str, Any] = field(default_factory=dict)


@dataclass
class ExpertSchema:
    out_dir: str = ""
    frames: int = 300000
    warmup_frames: int = 5000
    frames_per_batch: int = 100
    utd_ratio: float = 1.0
    num_workers: int = 1
    batch_size: int = 256
    buffer_size: int = 300000
    hidden: List[int] = field(default_factory=list)
    activation: str = "relu"
    lr: ExpertLrSchema = field(default_factory=ExpertLrSchema)
    gamma: float = 0.99
    tau: float = 0.005
    alpha_init: float = 1.0
    target_entropy: Any = "auto"  # "auto" or a number (the trainer's check judges it)
    critic_layer_norm: bool = False
    update: str = "fused"
    eval: ExpertEvalEverySchema = field(default_factory=ExpertEvalEverySchema)
    init_policy: Optional[str] = None
    critic_pretrain_updates: int = 0
    critic_pretrain_tau: Optional[float] = None
    actor_ema: Optional[float] = None
    # {std, bias_std}: numbers or one per action dimension (checked by the trainer).
    actuator_noise: Dict[str, Any] = field(default_factory=lambda: {"std": 0.0, "bias_std": 0.0})
    demonstrations: DemonstrationsSchema = field(default_factory=DemonstrationsSchema)
    checkpoint_every_frames: int = 10000
    log_every_frames: int = 1000
    train_window: int = 50
    progress_bar: bool = True


@dataclass
class DatasetSchema:
    root: str = ""
    expert: str = "auto"
    transitions: int = 50000
    only_success: bool = True
    noise_std: float = 0.0
    seed: int = 0
    max_episodes: int = 2000
    progress_bar: bool = True


@dataclass
class CaseGeneralizationSchema:
    scenario: str = "urban"
    iterations: int = 3
    eval_episodes: int = 50
    probe_episodes: int = 50
    failure_window: Optional[int] = None
    labeler_min_speed: Optional[float] = None  # drop the labeler's own states below this speed feature (null: keep all)
    earlier_iterations: str = "reservoir"  # how W_1 … W_(k-1) enter iteration k's training set: reservoir | all
    labeler: Any = "shipped"  # `shipped`, `scripted`, a policy.pt path or a {kind: path} mapping
    # labeler=scripted: {backend: GapAcceptance fields} (checked by mope.case_generalization.scripted_rule)
    gap_acceptance: Dict[str, Any] = field(default_factory=dict)
    renders: int = 2
    eval_labeler: bool = True  # play the labeler itself on the held-out episodes once (Fig. 4's reference line)
    num_workers: int = 0


#: Section name -> its schema. ``case_generalization`` exists only under its experiment configs.
SECTIONS: dict[str, type] = {
    "demo": DemoSchema,
    "expert_eval": ExpertEvalSchema,
    "expert_select": ExpertSelectSchema,
    "continual": ContinualSchema,
    "expert": ExpertSchema,
    "dataset": DatasetSchema,
    "case_generalization": CaseGeneralizationSchema,
}


#: The ConfigStore group the section schemas are stored under.
SCHEMA_GROUP = "schema"


def register_schemas() -> None:
    """Stores every section schema in Hydra's ConfigStore as ``schema/<section>`` (idempotent)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, schema in SECTIONS.items():
        cs.store(group=SCHEMA_GROUP, name=name, node=schema, provider="mope")


def section_schema(name: str) -> DictConfig:
    """The registered schema of section ``name`` (from the ConfigStore; registered on first use)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    try:
        return cs.load(f"{SCHEMA_GROUP}/{name}.yaml").node
    except Exception:  # not registered yet in this process (a library caller, not train.py)
        register_schemas()
        return cs.load(f"{SCHEMA_GROUP}/{name}.yaml").node


# ------------------------------------------------------------------------------------ checking
def _key_of(section: str, exc: OmegaConfBaseException) -> str:
    key = getattr(exc, "full_key", None) or getattr(exc, "key", None) or ""
    return f"{section}.{key}" if key else section


def check_section(name: str, node: Any) -> None:
    """Checks one section against its schema; raises :class:`ConfigError` naming the first bad key."""
    schema = section_schema(name)
    if not OmegaConf.is_dict(node) and not isinstance(node, dict):
        raise ConfigError(f"config key `{name}`: got {node!r}; it must be a section of keys")
    try:
        values = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else dict(node)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"config key `{_key_of(name, exc)}`: {_reason(exc)}") from exc
    try:
        OmegaConf.merge(schema, values)
    except ConfigKeyError as exc:
        key = _key_of(name, exc)
        parent = key.rsplit(".", 1)[0]
        known = _known_keys(SECTIONS[name], key[len(name) + 1:].rsplit(".", 1)[0] if "." in key[len(name) + 1:] else "")
        raise ConfigError(f"config key `{key}`: no such key under `{parent}`; the keys there are "
                          f"{', '.join(known)} (check the spelling)") from exc
    except OmegaConfBaseException as exc:
        raise ConfigError(f"config key `{_key_of(name, exc)}`: {_reason(exc)}") from exc


def _known_keys(schema: type, sub: str) -> list[str]:
    node = OmegaConf.structured(schema)
    for part in [p for p in sub.split(".") if p]:
        node = node[part]
    return sorted(node.keys())


def _reason(exc: OmegaConfBaseException) -> str:
    msg = str(exc).splitlines()[0].strip()
    return msg or type(exc).__name__


def check_sections(cfg: DictConfig) -> None:
    """Checks every stage section present in ``cfg`` against :data:`SECTIONS`."""
    for name in SECTIONS:
        if name in cfg and cfg[name] is not None:
            check_section(name, cfg[name])
        elif name != "case_generalization" and name not in cfg:
            raise ConfigError(f"config key `{name}` is missing; it comes from conf/config.yaml (was it deleted?)")
