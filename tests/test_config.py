"""Config composition, start-up validation and the logger group."""

import pickle

import pytest
from omegaconf import OmegaConf

from mope.config import CONF_DIR, ConfigError, compose
from mope.envs import ScenarioSpec, load_scenario, scenario_from_config
from mope.envs.factory import make_env_factory

GROUPS = {group: sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml")) for group in ("env", "logger")}


def test_default_config_composes_with_every_scenario():
    cfg = compose()
    assert cfg.stage == "continual" and cfg.method.name == "mope" and cfg.env.backend == "metadrive"
    assert set(cfg.scenarios) == {"intersection", "circular", "roundabout", "urban"}
    for name in cfg.scenarios:
        spec = scenario_from_config(cfg, name)
        assert spec.train_seeds.start == cfg.scenarios[name].train_seeds.start
        assert not spec.train_seeds.overlaps(spec.eval_seeds)
    assert cfg.hydra.run.dir.startswith("runs/")


@pytest.mark.parametrize("group,option", [(g, o) for g, opts in GROUPS.items() for o in opts if o != "none"])
def test_every_group_option_composes(group, option):
    cfg = compose([f"{group}={option}"])
    assert cfg[group] is not None


def test_logger_none_turns_logging_off(tmp_path):
    from mope.logging import make_logger

    cfg = compose(["logger=none"])
    assert cfg.logger is None and make_logger(cfg, tmp_path, exp_name="t") is None


@pytest.mark.parametrize("group,option", [("logger", o) for o in GROUPS["logger"] if o != "none"])
def test_every_logger_writes_under_the_run_dir(tmp_path, group, option):
    from mope.logging import make_logger

    cfg = compose([f"logger={option}"])
    logger = make_logger(cfg, tmp_path, exp_name="t")
    logger.log_scalar("eval/success", 0.5, step=1)
    if option == "wandb":
        import wandb

        wandb.finish()
    assert any(p.is_file() for p in tmp_path.rglob("*")), f"{option} wrote nothing under the run dir"


def test_unknown_scenario_names_the_key_and_choices():
    cfg = compose(["scenario=highway_merge"])
    with pytest.raises(ConfigError, match=r"`scenario`.*circular, intersection, roundabout, urban"):
        scenario_from_config(cfg)


def test_unknown_backend_names_the_key():
    cfg = compose(["env.backend=carla"])
    with pytest.raises(ConfigError, match=r"`env.backend`.*highway, metadrive"):
        make_env_factory(cfg)


@pytest.mark.parametrize("override,pattern", [
    ("stage=nope", r"`stage`.*continual, demo"),
    ("env.backend=carla", r"`env.backend`.*highway, metadrive, toy"),
    ("scenario=motorway", r"`scenario`.*circular, intersection, roundabout, urban"),
    ("scenarios.urban.horizon=0", r"`scenarios.urban.horizon`"),
])
def test_run_refuses_bad_values_before_any_stage_starts(override, pattern, monkeypatch):
    import mope.run

    monkeypatch.setattr(mope.run, "_resolve", lambda target: pytest.fail("a stage started"))
    with pytest.raises(ConfigError, match=pattern):
        mope.run.run(compose([override]))


@pytest.mark.parametrize("override,key", [
    ("scenarios.roundabout.traffic_density=-0.1", "scenarios.roundabout.traffic_density"),
    ("scenarios.roundabout.traffic_density=1.5", "scenarios.roundabout.traffic_density"),
    ("scenarios.roundabout.horizon=0", "scenarios.roundabout.horizon"),
    ("scenarios.roundabout.horizon=-5", "scenarios.roundabout.horizon"),
    ("scenarios.roundabout.eval_seeds.start=100", "scenarios.roundabout.eval_seeds"),
    ("scenarios.roundabout.train_seeds.num=0", "scenarios.roundabout.train_seeds.num"),
    ("scenarios.roundabout.kind=motorway", "scenarios.roundabout.kind"),
    ("+scenarios.roundabout.lanes=3", "scenarios.roundabout"),
    ("scenarios.roundabout.reward.crash_penalty=-5", "scenarios.roundabout.reward.crash_penalty"),
])
def test_impossible_values_fail_at_start_up(override, key):
    cfg = compose(["scenario=roundabout", override])
    with pytest.raises(ConfigError, match=f"`{key}`"):
        scenario_from_config(cfg)


def test_unknown_metadrive_option_names_the_key():
    from mope.envs.metadrive_backend import metadrive_config

    spec = load_scenario("circular", {"metadrive": {"radius": 10}})
    with pytest.raises(ConfigError, match=r"`scenarios.circular.metadrive`.*radius"):
        metadrive_config(spec, "train", {})


def test_spec_round_trips_through_a_plain_dict():
    spec = load_scenario("urban")
    raw = spec.to_dict()
    assert ScenarioSpec.from_config(raw.pop("name"), raw) == spec


def test_env_factory_is_picklable_and_holds_plain_data():
    cfg = compose(["scenario=circular", "scenarios.circular.traffic_density=0.0"])
    factory = make_env_factory(cfg, split="eval", seed=3)
    clone = pickle.loads(pickle.dumps(factory))
    assert clone == factory and clone.scenario["traffic_density"] == 0.0 and clone.split == "eval"
    OmegaConf.create(clone.scenario)  # plain containers only


def _rollout_in_worker(factory):
    env = factory()
    try:
        td = env.rollout(5)
        return tuple(td["next", "observation"].shape)
    finally:
        env.close()


def test_env_factory_builds_in_a_spawned_process():
    import multiprocessing as mp

    factory = make_env_factory(compose(["scenario=circular"]), seed=0)
    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.apply(_rollout_in_worker, (factory,)) == (5, 259)


def test_section_schemas_live_in_the_config_store_and_match_the_yaml():
    from hydra.core.config_store import ConfigStore
    from hydra.errors import ConfigCompositionException

    from mope.schema import SECTIONS, section_schema

    cfg = compose(["+experiment=case_generalization"])  # the only config with every section
    for name, schema in SECTIONS.items():
        node = ConfigStore.instance().load(f"schema/{name}.yaml").node
        assert OmegaConf.get_type(node) is schema and section_schema(name) == node
        # every key the YAML sets is one the schema names, and the other way round
        assert set(cfg[name].keys()) == set(node.keys()), name
    # a config that puts the schema under its section gets Hydra's own type check while composing
    assert compose(["+schema@continual=continual"]).continual.steps_per_task == cfg.continual.steps_per_task
    with pytest.raises(ConfigCompositionException, match="continual.steps_per_task=abc"):
        compose(["+schema@continual=continual", "continual.steps_per_task=abc"])


def test_protocols_name_their_folders_and_the_paper_protocol_sets_the_authors_env():
    heldout, paper = compose([]), compose(["protocol=paper"])
    assert heldout.protocol.name == "heldout"
    assert heldout.continual.out_dir == "runs/continual/default/metadrive/paper/mope/seed=0"  # as before protocols
    assert paper.continual.out_dir == "runs/continual/default/metadrive-paper/paper/mope/seed=0"
    assert paper.expert.out_dir == "runs/experts/metadrive-paper/intersection"
    for name in ("intersection", "circular", "roundabout"):
        spec = scenario_from_config(paper, name)
        assert (spec.map_seed, spec.traffic_density, spec.horizon, spec.reward.lateral) == (5, 0.2, 1000, True)
        assert scenario_from_config(heldout, name).map_seed is None
    # urban (case generalization) too, on MetaDrive in the paper's block form; held-out urban keeps its random maps
    urban = scenario_from_config(paper, "urban")
    assert (urban.map_seed, urban.traffic_density, urban.horizon, urban.reward.lateral) == (5, 0.2, 1000, True)
    assert urban.metadrive["map"] == "XCO" and "map" not in scenario_from_config(heldout, "urban").metadrive
    # the shipped experts are the held-out protocol's: selection under the paper protocol does not ship
    # over them (its expert_eval writes eval-paper.json: tests/test_expert_eval.py)
    assert not paper.expert_select.ship
    with pytest.raises(ConfigError, match=r"scenarios\.circular\.map_seed"):
        scenario_from_config(compose(["protocol=paper", "scenarios.circular.map_seed=-1"]), "circular")
    with pytest.raises(ConfigError, match=r"scenarios\.circular\.reward\.lateral"):
        scenario_from_config(compose(["+scenarios.circular.reward.lateral=maybe"]), "circular")
