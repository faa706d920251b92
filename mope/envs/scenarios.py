"""Scenario specs: what a driving task is, independent of the simulator that runs it.

A spec is built from one entry of the ``scenarios`` config node (``conf/scenarios/<name>.yaml``)
and validated at start-up, so a wrong value fails before any simulator starts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from mope.config import ConfigError, check_choice, require, to_container

#: Scenario kinds the backends know how to build.
KINDS = ("intersection", "circular", "roundabout", "urban")
#: Simulators a scenario can run on.
BACKENDS = ("metadrive", "highway")
#: Which seed range an env draws its episodes from.
SPLITS = ("train", "eval")


@dataclass(frozen=True)
class SeedRange:
    """Seeds ``start, start + 1, ..., start + num - 1``."""

    start: int
    num: int

    def __contains__(self, seed: int) -> bool:
        return self.start <= seed < self.start + self.num

    def overlaps(self, other: "SeedRange") -> bool:
        """Whether two ranges share a seed."""
        return self.start < other.start + other.num and other.start < self.start + self.num

    @property
    def stop(self) -> int:
        return self.start + self.num


@dataclass(frozen=True)
class RewardSpec:
    """Eq. 4 of the paper: ``R = c1·(d_t − d_{t−1}) + c2·v_t/v_max + R_t``."""

    c1: float = 1.0
    c2: float = 0.1
    success_reward: float = 10.0
    crash_penalty: float = 5.0
    out_of_road_penalty: float = 5.0
    #: Scale the driving term by MetaDrive's lateral factor ``clip(1 − 2|lateral| / lane width, 0, 1)``
    #: (``use_lateral_reward``, as in the authors' evaluation env): progress off the lane centre pays less.
    lateral: bool = False


@dataclass(frozen=True)
class ScenarioSpec:
    """One driving task.

    Attributes:
        name: the key under ``scenarios`` (e.g. ``intersection``).
        kind: one of :data:`KINDS`; decides the road layout on every backend.
        traffic_density: IDM traffic density (vehicles per lane per ~10 m on MetaDrive; the
            highway backend maps it onto its own vehicle count).
        horizon: env steps (0.1 s each) before an episode times out.
        train_seeds: the seeds training episodes draw from.
        eval_seeds: held-out seeds for evaluation; disjoint from ``train_seeds``.
        reward: the eq. 4 coefficients and terminal values.
        metadrive: MetaDrive-specific options (map, destination lane, block parameters).
        highway: highway-env-specific options.
        map_seed: ``None`` (default): each episode's seed picks its map (road layout) and its
            traffic. A seed: every episode plays the map of this seed, and the episode's seed (from
            ``train_seeds`` / ``eval_seeds``) draws only the traffic — the authors' evaluation
            protocol (one map, random traffic; ``conf/protocol/paper.yaml``).
    """

    name: str
    kind: str
    traffic_density: float
    horizon: int
    train_seeds: SeedRange
    eval_seeds: SeedRange
    reward: RewardSpec = field(default_factory=RewardSpec)
    metadrive: Mapping[str, Any] = field(default_factory=dict)
    highway: Mapping[str, Any] = field(default_factory=dict)
    map_seed: int | None = None

    def seeds(self, split: str) -> SeedRange:
        """The seed range of ``split`` (``train`` or ``eval``)."""
        check_choice(split, SPLITS, "split")
        return self.train_seeds if split == "train" else self.eval_seeds

    def to_dict(self) -> dict[str, Any]:
        """A plain dict that :meth:`from_config` turns back into an equal spec."""
        return dataclasses.asdict(self)

    @classmethod
    def from_config(cls, name: str, cfg: Mapping[str, Any]) -> "ScenarioSpec":
        """Validates one ``scenarios.<name>`` config node and builds its spec.

        Raises:
            ConfigError: naming the offending key (``scenarios.<name>.<field>``) and what to do.
        """
        cfg = dict(to_container(cfg))
        cfg.pop("name", None)
        key = f"scenarios.{name}"
        known = {f.name for f in dataclasses.fields(cls)} - {"name"}
        unknown = sorted(set(cfg) - known)
        require(not unknown, f"{key}", f"unknown fields {unknown}; known fields are {sorted(known)}")
        for required in ("kind", "traffic_density", "horizon", "train_seeds", "eval_seeds"):
            require(required in cfg, f"{key}.{required}", "missing; add it to the scenario's yaml")
        check_choice(cfg["kind"], KINDS, f"{key}.kind")
        density = cfg["traffic_density"]
        require(
            isinstance(density, (int, float)) and 0.0 <= density <= 1.0,
            f"{key}.traffic_density",
            f"got {density!r}; it must be a number in [0, 1]",
        )
        horizon = cfg["horizon"]
        require(
            isinstance(horizon, int) and not isinstance(horizon, bool) and horizon > 0,
            f"{key}.horizon",
            f"got {horizon!r}; it must be a positive integer (env steps of 0.1 s)",
        )
        ranges = {}
        for split in SPLITS:
            rkey = f"{key}.{split}_seeds"
            raw = cfg[f"{split}_seeds"]
            require(
                isinstance(raw, Mapping) and set(raw) == {"start", "num"},
                rkey,
                f"got {raw!r}; write it as {{start: <int >= 0>, num: <int > 0>}}",
            )
            require(isinstance(raw["start"], int) and raw["start"] >= 0, f"{rkey}.start", "must be an integer >= 0")
            require(isinstance(raw["num"], int) and raw["num"] > 0, f"{rkey}.num", "must be an integer > 0")
            ranges[split] = SeedRange(int(raw["start"]), int(raw["num"]))
        require(
            not ranges["train"].overlaps(ranges["eval"]),
            f"{key}.eval_seeds",
            f"[{ranges['eval'].start}, {ranges['eval'].stop}) overlaps train_seeds "
            f"[{ranges['train'].start}, {ranges['train'].stop}); held-out seeds must be disjoint",
        )
        reward_cfg = dict(cfg.get("reward") or {})
        reward_fields = {f.name for f in dataclasses.fields(RewardSpec)}
        bad = sorted(set(reward_cfg) - reward_fields)
        require(not bad, f"{key}.reward", f"unknown terms {bad}; known terms are {sorted(reward_fields)}")
        for term in ("crash_penalty", "out_of_road_penalty"):
            if term in reward_cfg:
                require(reward_cfg[term] >= 0, f"{key}.reward.{term}", "a penalty is subtracted: give it as a value >= 0")
        lateral = reward_cfg.pop("lateral", False)
        require(isinstance(lateral, bool), f"{key}.reward.lateral", f"got {lateral!r}; use true or false")
        map_seed = cfg.get("map_seed")
        require(map_seed is None or (isinstance(map_seed, int) and not isinstance(map_seed, bool) and map_seed >= 0),
                f"{key}.map_seed", f"got {map_seed!r}; give an integer >= 0 (one map for every episode) or null")
        return cls(
            name=name,
            kind=cfg["kind"],
            traffic_density=float(density),
            horizon=int(horizon),
            train_seeds=ranges["train"],
            eval_seeds=ranges["eval"],
            reward=RewardSpec(**{k: float(v) for k, v in reward_cfg.items()}, lateral=lateral),
            metadrive=dict(cfg.get("metadrive") or {}),
            highway=dict(cfg.get("highway") or {}),
            map_seed=None if map_seed is None else int(map_seed),
        )


def choose_scenario_seed(spec: ScenarioSpec, split: str, np_random, options: Mapping[str, Any] | None) -> int:
    """The scenario seed of the next episode, the same rule on every backend.

    ``options["scenario_seed"]`` picks one exactly (it must lie in the split's range); otherwise it
    is drawn from the split's range with the env's ``np_random`` (seeded by ``reset(seed=...)``).

    Raises:
        ValueError: for a scenario seed outside ``scenarios.<name>.<split>_seeds``.
    """
    seeds = spec.seeds(split)
    if options and "scenario_seed" in options:
        scenario_seed = int(options["scenario_seed"])
        if scenario_seed not in seeds:
            raise ValueError(
                f"scenario_seed {scenario_seed} is outside scenarios.{spec.name}.{split}_seeds [{seeds.start}, {seeds.stop})")
        return scenario_seed
    return seeds.start + int(np_random.integers(seeds.num))


def scenario_from_config(cfg: Any, name: str | None = None) -> ScenarioSpec:
    """Picks scenario ``name`` (default: ``cfg.scenario``) from a composed top-level config."""
    name = cfg.scenario if name is None else name
    scenarios = cfg.scenarios
    check_choice(name, list(scenarios.keys()), "scenario")
    return ScenarioSpec.from_config(name, scenarios[name])


def load_scenario(name: str, overrides: Mapping[str, Any] | None = None) -> ScenarioSpec:
    """Loads the shipped spec ``conf/scenarios/<name>.yaml`` (used by the gymnasium ids).

    Args:
        name: a file name in ``conf/scenarios/``.
        overrides: top-level fields to replace, e.g. ``{"traffic_density": 0.0}``.
    """
    from omegaconf import OmegaConf

    from mope.config import CONF_DIR

    folder = CONF_DIR / "scenarios"
    path = folder / f"{name}.yaml"
    if not path.exists():
        choices = sorted(p.stem for p in folder.glob("*.yaml"))
        raise ConfigError(f"scenario {name!r} is not in {folder}; valid choices are {', '.join(choices)}")
    cfg = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    for k, v in (overrides or {}).items():
        if isinstance(v, Mapping) and isinstance(cfg.get(k), Mapping):
            cfg[k] = {**cfg[k], **v}
        else:
            cfg[k] = v
    return ScenarioSpec.from_config(name, cfg)
