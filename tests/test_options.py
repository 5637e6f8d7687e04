"""Options declared once: the typed YAML loader, validation, flags and tables derived from the
declarations, the CLIs' ranges, and Meshcat's listening address."""

import dataclasses
import logging
import math
import re
import time
from dataclasses import dataclass
from types import SimpleNamespace
from typing import List, Literal, Optional, Tuple

import numpy as np
import pytest

from diagrams import build_room1_map, campaign, evaluate_map, room1_teleop
from diagrams import options as option_tables
from nerfcbf_drake.campaign.config import CampaignConfig, load_campaign_config
from nerfcbf_drake.campaign.suite import SuiteConfig, load_suite
from nerfcbf_drake.config import TeleopConfig, load_config
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.options import (
    MAX_YAML_NODES,
    Range,
    add_flags,
    apply_flags,
    check_options,
    dump_yaml,
    load_yaml,
    option,
    walk,
)
from nerfcbf_drake.registry import CONTROLLERS, Registry
from tests.test_cli_errors import RUN, one_error_line, private_cache  # noqa: F401 (fixture)

# ------------------------------------------------------------------------------------------
# A schema of every kind of field, standing for any config.

FLAVOURS = Registry("flavour")
FLAVOURS.add("plain", "no topping")


@dataclass
class Inner:
    gain: float = option(1.0, help="a gain", range="(0, 10]")
    name: Optional[str] = option(None, help="a name or null")


@dataclass
class Toy:
    count: int = option(3, help="how many", range="[1, 100]", flag=True)
    rate: float = option(math.inf, help="per second", range="(0, inf]", flag="--per-second")
    mode: Literal["fast", "slow"] = option("fast", help="how", flag=True)
    flavour: str = option("plain", help="taste", choices=FLAVOURS, flag=True)
    on: bool = option(True, help="turn it off", flag="--off")
    tags: List[str] = option(default_factory=list, help="labels", flag="--tag")
    point: List[float] = option(default_factory=list, help="x y", flag=True, metavar=("X", "Y"))
    pair: Tuple[int, int] = option((1, 2), help="two ints", range="[0, 9]")
    inner: Inner = option(default_factory=lambda: Inner(gain=2.0), help="nested")
    items: List[Inner] = option(default_factory=list, help="nested list")


def test_yaml_reads_every_kind_of_field_and_keeps_nested_defaults(tmp_path):
    path = tmp_path / "toy.yaml"
    path.write_text(
        "count: 7\nrate: .inf\nmode: slow\ntags: [a, b]\npoint: [1, 2.5]\npair: [3, 4]\n"
        "inner: {name: x}\nitems:\n  - {gain: 0.5}\n  - {name: null}\n"
    )
    toy = load_yaml(Toy, path)
    assert (toy.count, toy.rate, toy.mode, toy.tags, toy.point) == (
        7,
        math.inf,
        "slow",
        ["a", "b"],
        [1.0, 2.5],
    )
    assert toy.pair == (3, 4) and isinstance(toy.point[0], float)
    assert toy.inner == Inner(gain=2.0, name="x")  # The default's gain is kept.
    assert toy.items == [Inner(gain=0.5), Inner()]  # A list item starts from the class default.
    assert load_yaml(Toy, text="") == Toy()
    # YAML 1.2 numbers PyYAML reads as text, and JSON's Infinity, are numbers for a float key.
    assert load_yaml(Inner, text="gain: 3.6e6").gain == 3.6e6
    assert load_yaml(Toy, text='{"rate": Infinity}').rate == math.inf
    # A str option takes the text as written, where YAML 1.1 would read a bool or a number.
    assert load_yaml(TeleopConfig, text="mapping: off\nmap: 2021\n").mapping == "off"
    assert load_yaml(TeleopConfig, text="mapping: off\nmap: 2021\n").map == "2021"


def test_dump_yaml_reads_back_the_same_config():
    config = TeleopConfig(start=[1.0, 2.0, 0.5, 3.0], duration=4.0, headless=True)
    config.cbf.d_c, config.depth_noise.dropout = 0.3, 0.02
    config.nerf_nav.body_points = (3, 4, 5)
    assert load_yaml(TeleopConfig, text=dump_yaml(config)) == config
    assert load_yaml(TeleopConfig, text=dump_yaml(TeleopConfig())) == TeleopConfig()


@pytest.mark.parametrize(
    "text, needles",
    [
        ("count: 1\ncount: 2\n", ["line 2", "'count' given twice", "first at line 1"]),
        ("inner:\n  gain: 1\n  gain: 2\n", ["line 3", "'inner.gain' given twice"]),
        ("cuont: 1\n", ["line 1", "unknown key 'cuont' of Toy (did you mean 'count'?)"]),
        ("zzz: 1\n", ["unknown key 'zzz' of Toy (keys: count, rate, mode"]),
        ("pair: !!python/tuple [1, 2]\n", ["'pair'", "tag tag:yaml.org,2002:python/tuple"]),
        ("inner: {gian: 1}\n", ["line 1", "unknown key 'inner.gian'"]),
        ("count: 1.5\n", ["line 1", "'count'", "expected int", "1.5"]),
        ("count: true\n", ["'count'", "expected int"]),
        ("mode: medium\n", ["'mode'", "'medium' is not one of fast, slow"]),
        ("pair: [1, 2, 3]\n", ["'pair'", "expected list of 2 int, got 3"]),
        ("tags: a\n", ["'tags'", "expected list of str"]),
        ("inner: 3\n", ["'inner'", "expected a mapping"]),
        ("items: [3]\n", ["'items[0]'", "expected a mapping"]),
        ("a: [\n", ["line 2"]),
        ("inner: {<<: {gain: 3}}\n", ["line 1", "merge keys (<<) are not supported"]),
        ("count: 1\n---\ncount: 2\n", ["single document"]),
        (
            "mode: !!python/object:os.system x\n",
            ["'mode'", "python/object:os.system", "not supported"],
        ),
        ("count: !custom 3\n", ["'count'", "tag !custom is not supported"]),
        ("rate: !!float x\n", ["'rate'", "could not convert"]),
        ("flavour:\n", ["'flavour'", "expected str, got null"]),
    ],
)
def test_yaml_errors_are_one_line_naming_the_file_line_and_key(text, needles):
    with pytest.raises(UserError) as e:
        load_yaml(Toy, "toy.yaml", text=text)
    message = str(e.value)
    assert "\n" not in message and message.startswith("bad config file toy.yaml")
    for needle in needles:
        assert needle in message, (needle, message)


def billion_laughs(levels=9):
    """A list whose item k aliases item k-1 ten times: 10^(levels-1) leaves once expanded,
    a few hundred bytes as written."""
    items = ['&a0 ["lol"]'] + [
        f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, levels)
    ]
    return "[" + ", ".join(items) + "]"


@pytest.mark.parametrize("key", ["script", "start", "cbf", "boxes", "nope"])
def test_an_alias_bomb_is_refused_quickly_under_any_key(tmp_path, key):
    path = tmp_path / "bomb.yaml"
    path.write_text(f"policy: forward\n{key}: {billion_laughs()}\n")
    start = time.perf_counter()
    with pytest.raises(UserError) as e:
        load_config(path)
    assert time.perf_counter() - start < 2.0
    assert "bomb.yaml, line 2" in str(e.value) and "\n" not in str(e.value)


def test_an_alias_bomb_that_fits_the_schema_stops_at_the_expansion_bound():
    # Every alias is of the right type here, so only the bound stops the expansion: l4 holds
    # 10^4 lists of ten floats.
    @dataclass
    class Layers:
        l0: List[float] = option(default_factory=list, help="")
        l1: List[List[float]] = option(default_factory=list, help="")
        l2: List[List[List[float]]] = option(default_factory=list, help="")
        l3: List[List[List[List[float]]]] = option(default_factory=list, help="")
        l4: List[List[List[List[List[float]]]]] = option(default_factory=list, help="")

    text = (
        "l0: &l0 ["
        + ", ".join(["1.0"] * 10)
        + "]\n"
        + "".join(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]\n" for i in range(1, 5))
    )
    start = time.perf_counter()
    with pytest.raises(UserError) as e:
        load_yaml(Layers, "layers.yaml", text=text)
    assert "line 5: key 'l4[" in str(e.value)
    assert f"expands to more than {MAX_YAML_NODES} values" in str(e.value)
    assert time.perf_counter() - start < 2.0
    small = load_yaml(Layers, text=text.rsplit("l4:", 1)[0])  # 10^4 values: fine.
    assert np.asarray(small.l3).shape == (10, 10, 10, 10)


@dataclass
class Tree:
    children: List["Tree"] = option(default_factory=list, help="")


def test_a_recursive_alias_is_refused():
    with pytest.raises(UserError, match="levels"):
        load_yaml(Tree, "tree.yaml", text="children: &c [{children: *c}]\n")


# ------------------------------------------------------------------------------------------
# Validation.


def test_ranges_read_as_written():
    r = Range.parse("[0, 1)")
    assert 0.0 in r and 0.5 in r and 1.0 not in r and math.nan not in r and True not in r
    inf = Range.parse("(0, inf]")
    assert math.inf in inf and 0.0 not in inf and -math.inf not in inf
    assert math.inf not in Range.parse("[0, inf)")
    with pytest.raises(ValueError, match="empty"):
        Range.parse("[2, 1]")


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"count": 0}, "count must lie in [1, 100], got 0"),
        ({"count": 2.0}, "count must be an integer, got 2.0"),
        ({"rate": math.nan}, "rate must lie in (0, inf], got nan"),
        ({"mode": "medium"}, "mode must be one of fast, slow, got 'medium'"),
        ({"flavour": "salt"}, "unknown flavour 'salt'"),
        ({"point": [1.0, math.inf]}, "point[1] must be a finite number, got inf"),
        ({"pair": (1, 10)}, "pair[1] must lie in [0, 9], got 10"),
        ({"inner": Inner(gain=0.0)}, "inner.gain must lie in (0, 10], got 0"),
        ({"items": [Inner(), Inner(gain=11.0)]}, "items[1].gain must lie in (0, 10], got 11"),
        ({"on": 1}, "on must be true or false"),
    ],
)
def test_check_options_names_the_dotted_key_and_value(changes, message):
    check_options(Toy())
    with pytest.raises(UserError) as e:
        check_options(dataclasses.replace(Toy(), **changes))
    assert message in str(e.value)


def test_a_name_registered_later_is_a_valid_choice(monkeypatch):
    monkeypatch.setattr(FLAVOURS, "_choices", dict(FLAVOURS._choices))
    FLAVOURS.add("mint", "late")
    check_options(Toy(flavour="mint"))


# ------------------------------------------------------------------------------------------
# Adding an option is one field: its flag, YAML key, check and table rows follow.


def test_one_field_gives_the_flag_the_yaml_key_the_check_and_the_row():
    import argparse

    @dataclass
    class Run(Toy):
        wheel_slip: float = option(
            0.0, help="fraction of a command lost to slip", range="[0, 1)", flag=True
        )

    parser = argparse.ArgumentParser()
    bindings = add_flags(parser, Run)
    args = parser.parse_args(["--wheel-slip", "0.1", "--per-second", "2", "--off"])
    run = apply_flags(args, Run(), bindings)
    assert (run.wheel_slip, run.rate, run.on) == (0.1, 2.0, False)
    args = parser.parse_args(["--tag", "a", "--tag", "b", "--point", "1", "2", "--mode", "slow"])
    assert apply_flags(args, Run(), bindings).tags == ["a", "b"]
    assert apply_flags(args, Run(), bindings).point == [1.0, 2.0]
    assert load_yaml(Run, text="wheel_slip: 0.25").wheel_slip == 0.25
    with pytest.raises(UserError, match=r"wheel_slip must lie in \[0, 1\), got 1.5"):
        check_options(Run(wheel_slip=1.5))
    spec = next(s for s in walk(Run) if s.key == "wheel_slip")
    assert spec.flag == "--wheel-slip"
    assert "fraction of a command lost" in parser.format_help()
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "medium"])


# ------------------------------------------------------------------------------------------
# The README's table, docs/options.md, the CLIs' flags and the YAML schema agree.

ACTIONS = {
    "teleop": {"-h", "--help", "--config"},
    "campaign": {
        "-h",
        "--help",
        "--config",
        "--suite",
        "--compare",
        "--common-only",
        "--quick",
        "--html-replays",
        "--no-progress",
    },
}


def table_rows(text):
    """[(key, teleop flag, campaign flag)] of the Markdown tables in a generated section."""
    rows = []
    for line in option_tables.section(text).splitlines():
        cells = [c.strip().strip("`") for c in re.split(r"(?<!\\)\|", line.strip()[1:-1])]
        if len(cells) == len(option_tables.COLUMNS) and cells[0] not in ("YAML key", "---"):
            rows.append(tuple(cells[:3]))
    return rows


def parser_flags(parser):
    return {s for a in parser._actions for s in a.option_strings}


def test_the_tables_are_generated_from_the_declarations():
    assert option_tables.stale() == [], "run python -m diagrams.options --write"


def test_readme_table_flags_are_the_clis_flags():
    rows = table_rows(option_tables.FILES["readme"].read_text())
    for cli, column, module in (("teleop", 1, room1_teleop), ("campaign", 2, campaign)):
        in_table = {row[column] for row in rows if row[column]}
        # An option's older names (`aliases`: --dynamics for --robot) are flags too, shown in
        # its help, not as rows.
        aliases = {
            "--" + a.replace("_", "-")
            for schema in (TeleopConfig, CampaignConfig)
            for spec in walk(schema)
            for a in spec.info.aliases
        }
        assert in_table == parser_flags(module.make_parser()[0]) - ACTIONS[cli] - aliases, cli


def flatten(schema):
    """Every YAML key of a schema, lists of dataclasses as `key[]`."""
    return [s.key for s in walk(schema)]


def test_docs_table_holds_every_yaml_key_and_each_loads():
    rows = table_rows(option_tables.FILES["docs"].read_text())
    keys = [row[0] for row in rows]
    run_keys = flatten(TeleopConfig)
    campaign_keys = [k for k in flatten(CampaignConfig) if not k.startswith("run.")]
    assert keys[: len(run_keys)] == run_keys
    assert keys[len(run_keys) : len(run_keys) + len(campaign_keys)] == campaign_keys
    assert {"description", "parts", "parts[].name", "parts[].compare_with"} <= set(keys)
    # Each key (with its default as the value) loads from YAML: the table is the schema.
    default = TeleopConfig()
    for key in run_keys:
        if "[]" in key:
            continue
        value = default
        for part in key.split("."):
            value = getattr(value, part)
            if value is None:  # A null group (limits: the robot's): its keys make one.
                break
        if value is None and key.count(".") > 0:
            continue
        text = dump_yaml_value(key, value)
        assert load_yaml(TeleopConfig, text=text) == default, key


def dump_yaml_value(key, value):
    *owners, name = key.split(".")
    import yaml

    data = {name: dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value}
    for owner in reversed(owners):
        data = {owner: data}

    def plain(x):
        if isinstance(x, tuple):
            return [plain(v) for v in x]
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, list):
            return [plain(v) for v in x]
        return x

    return yaml.safe_dump(plain(data))


def test_defaults_agree_between_the_classes_and_the_command_lines():
    assert room1_teleop.config_from_args(room1_teleop.parse_args([])) == TeleopConfig()
    assert campaign.config_from_args(campaign.parse_args([])) == CampaignConfig()
    assert load_config(None) == TeleopConfig() and load_campaign_config(None) == CampaignConfig()


# ------------------------------------------------------------------------------------------
# The CLIs: duplicate keys, alias bombs and numbers out of range are one line, exit 2.


def test_a_key_given_twice_in_a_teleop_config_is_one_error_line(tmp_path, capsys):
    path = tmp_path / "run.yaml"
    path.write_text("duration: 1\npolicy: forward\nduration: 2\n")
    assert room1_teleop.main(RUN + ["--config", str(path)]) == 2
    one_error_line(capsys, "run.yaml, line 3", "'duration' given twice", "first at line 1")


def test_a_key_given_twice_in_a_campaign_or_a_suite_is_one_error_line(tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text("run:\n  cbf: {d_c: 0.1, d_c: 0.2}\n")
    assert campaign.main(["--config", str(path), "--out", str(tmp_path / "c")]) == 2
    one_error_line(capsys, "bad campaign config file", "c.yaml, line 2", "'run.cbf.d_c'")
    suite = tmp_path / "s.yaml"
    suite.write_text("parts:\n  - name: a\n    episodes: 1\n    episodes: 2\n")
    assert campaign.main(["--suite", str(suite), "--out", str(tmp_path / "s")]) == 2
    one_error_line(capsys, "bad suite file", "line 4", "'parts[0].episodes' given twice")


def test_an_alias_bomb_under_script_is_one_error_line_and_quick(tmp_path, capsys):
    path = tmp_path / "bomb.yaml"
    path.write_text(f"policy: scripted\nscript: {billion_laughs()}\n")
    start = time.perf_counter()
    assert room1_teleop.main(RUN + ["--config", str(path)]) == 2
    assert time.perf_counter() - start < 10.0
    one_error_line(capsys, "bomb.yaml, line 2", "'script[0]'")


def test_a_usage_error_is_one_error_line_too(capsys):
    for cli, argv in ((room1_teleop, ["--batch-size", "1.5"]), (campaign, ["--boxes", "1"])):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
        one_error_line(capsys, argv[0], "--help lists the options")


@pytest.mark.parametrize(
    "flags, needles",
    [
        (["--batch-size", "1000000000"], ["cbf.batch_size", "[1, 10000]", "1000000000"]),
        (["--start", "-2", "0", "-0.4", "1e20"], ["start yaw", "1e+20"]),
        (["--start", "-2", "0", "-0.4", "nan"], ["start[3]", "nan"]),
        (["--latency-ms", "1e9"], ["depth_noise.latency_ms", "[0, 1e4]"]),
        (["--scan-radius", "1e9"], ["scan_radius", "[0, 1e4]"]),
        (["--realtime-rate", "1e9"], ["realtime_rate", "[0, 1e3]"]),
    ],
)
def test_teleop_numbers_out_of_range(capsys, flags, needles):
    assert room1_teleop.main(RUN + flags) == 2
    one_error_line(capsys, *needles)


@pytest.mark.parametrize(
    "flags, needles",
    [
        (["--workers", "100000"], ["workers must lie in [0, 1024], got 100000"]),
        (["--workers", "-1"], ["workers must lie in [0, 1024], got -1"]),
        (["--episodes", "100000000"], ["episodes must lie in [1, 10000000]"]),
        (["--episode-seconds", "1e9"], ["episode_seconds must lie in (0, 1e5]"]),
        (["--timeout", "0"], ["timeout_s must lie in (0, 1e6]"]),
        (["--batch-size", "1000000000"], ["run.cbf.batch_size", "[1, 10000]"]),
        (["--worker-memory-mb", "nan"], ["worker_memory_mb", "nan"]),
        (["--boxes", "1", "99"], ["boxes[1] must lie in [1, 10], got 99"]),
    ],
)
def test_campaign_numbers_out_of_range(tmp_path, capsys, flags, needles):
    assert campaign.main(["--quick", "--out", str(tmp_path / "c")] + flags) == 2
    one_error_line(capsys, *needles)
    assert not (tmp_path / "c").exists()  # Refused before any work.


def test_suite_flags_out_of_range(tmp_path, capsys):
    assert campaign.main(["--suite", "paper", "--workers", "5000", "--out", str(tmp_path)]) == 2
    one_error_line(capsys, "workers must lie in [0, 1024], got 5000")
    assert campaign.main(["--suite", "paper", "--d-c", "0.2", "--out", str(tmp_path)]) == 2
    one_error_line(capsys, "--suite takes only", "--d-c")


def test_more_local_workers_than_cores_is_a_warning(caplog, monkeypatch):
    monkeypatch.setattr(campaign.os, "cpu_count", lambda: 2)
    with caplog.at_level(logging.WARNING, logger="nerfcbf_drake.campaign"):
        campaign.warn_about_workers(2, "")
        campaign.warn_about_workers(8, "127.0.0.1:6379")  # A cluster's cores are its own.
        assert not caplog.records
        campaign.warn_about_workers(8, "")
    assert "8 episodes in flight on this machine's 2 cores" in caplog.text


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["--minutes", "-1"], ["--minutes must lie in (0, 1e4], got -1"]),
        (["--minutes", "0"], ["--minutes must lie in (0, 1e4], got 0"]),
        (["--minutes", "nan"], ["--minutes", "nan"]),
        (["--threads", "0"], ["--threads must lie in [1, 1024], got 0"]),
        (["--seed", "-1"], ["--seed", "-1"]),
        (["--calibration-views", "0"], ["--calibration-views", "[1, 100000]"]),
    ],
)
def test_build_room1_map_numbers_out_of_range(capsys, argv, needles):
    assert build_room1_map.main(argv) == 2
    one_error_line(capsys, *needles)


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["--views", "0"], ["--views must lie in [1, 100000], got 0"]),
        (["--views", "-5"], ["--views", "-5"]),
        (["--tracking-seconds", "nan"], ["--tracking-seconds", "nan"]),
        (["--worst-case-seconds", "-1"], ["--worst-case-seconds", "-1"]),
    ],
)
def test_evaluate_map_numbers_out_of_range(tmp_path, capsys, argv, needles):
    assert evaluate_map.main(argv + ["--out", str(tmp_path / "e.json")]) == 2
    one_error_line(capsys, *needles)


def test_a_map_that_is_a_directory_says_so(tmp_path, capsys):
    directory = tmp_path / "maps"
    directory.mkdir()
    path = tmp_path / "map.yaml"
    path.write_text(f"map: {directory}\n")
    assert room1_teleop.main(RUN[:-4] + ["--predictor", "nerf", "--config", str(path)]) == 2
    one_error_line(capsys, str(directory), "is a directory")
    out = str(tmp_path / "e.json")
    assert evaluate_map.main(["--map", str(directory), "--out", out]) == 2
    one_error_line(capsys, str(directory), "is a directory")


def test_a_config_file_that_is_a_directory_says_so(tmp_path, capsys):
    assert room1_teleop.main(RUN + ["--config", str(tmp_path)]) == 2
    one_error_line(capsys, str(tmp_path), "is a directory")


# ------------------------------------------------------------------------------------------
# Registry: one factory per controller, reading only TeleopConfig's own fields.


def test_each_controller_has_its_own_factory():
    factories = [CONTROLLERS.get(name).factory for name in CONTROLLERS]
    assert len(set(factories)) == len(factories)


def test_nerf_navigation_reads_the_run_configs_nerf_nav():
    from conftest import WallPredictor

    from nerfcbf_drake.baselines import make_nerf_navigation_controller
    from nerfcbf_drake.baselines.density import GridDensity
    from nerfcbf_drake.robots.dynamics import make_model

    config = TeleopConfig(controller="nerf-navigation", seed=5, start=[0.0, 0.0, 0.0, 0.0])
    config.nerf_nav.first_iterations = 17
    density = GridDensity.from_function(
        lambda p: 1.0 - p[:, 0], lo=(-1.0, -1.0, -0.1), hi=(2.0, 1.0, 0.1), voxel=0.05
    )
    scene = SimpleNamespace(bounds=(np.array([-1.0, -1.0, -0.1]), np.array([2.0, 1.0, 0.1])))
    controller = make_nerf_navigation_controller(
        config, make_model("single"), WallPredictor(1.0), scene, density=density
    )
    assert controller.planner.config.first_iterations == 17
    assert controller.planner.config.seed == 5  # The run's seed, on a copy.
    assert config.nerf_nav.seed == 0


def test_a_campaign_passes_its_nerf_nav_to_each_episode_and_refuses_one_under_run():
    from nerfcbf_drake.campaign.generator import EpisodeGenerator, teleop_config

    config = CampaignConfig(controller="nerf-navigation", workers=0, episodes=1).validate()
    config.nerf_nav.replan_iterations = 9
    assert teleop_config(config, EpisodeGenerator(config).spec(0)).nerf_nav.replan_iterations == 9
    config.run.nerf_nav.replan_iterations = 3
    with pytest.raises(UserError, match="run.nerf_nav"):
        config.validate()


def test_a_campaign_refuses_to_record_rather_than_ignore_it(tmp_path):
    """`record` is a single run's (room1_teleop --record); under a campaign's `run` it would
    be dropped without a word, so it is refused naming the key."""
    path = tmp_path / "campaign.yaml"
    path.write_text(f"out: {tmp_path / 'out'}\nrun:\n  record: run.mcap\n")
    with pytest.raises(UserError, match=r"run.record: a campaign records no episode"):
        load_yaml(CampaignConfig, path=str(path)).validate()


# ------------------------------------------------------------------------------------------
# Meshcat listens on loopback by default.


def listening_addresses(port):
    """Local addresses (hex, as /proc/net/tcp{,6} write them) of the sockets listening on
    `port`."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except FileNotFoundError:
            continue
        for line in lines:
            fields = line.split()
            address, hex_port = fields[1].split(":")
            if int(hex_port, 16) == port and fields[3] == "0A":  # 0A: LISTEN.
                found.append(address)
    return found


LOOPBACK = {"0100007F", "00000000000000000000000001000000", "0000000000000000FFFF00000100007F"}


def test_meshcat_listens_on_loopback_only_by_default(caplog):
    assert TeleopConfig().meshcat_host == "localhost"
    with caplog.at_level(logging.WARNING):
        meshcat = room1_teleop.start_meshcat(TeleopConfig().meshcat_host)
    addresses = listening_addresses(meshcat.port())
    assert addresses and set(addresses) <= LOOPBACK, addresses
    assert "drive the robot" not in caplog.text
    del meshcat


def test_another_host_is_a_warning_naming_what_becomes_reachable(monkeypatch, caplog):
    import pydrake.geometry

    opened = []

    class FakeMeshcat:
        def __init__(self, params):
            opened.append(params.host)

        def port(self):
            return 7000

    monkeypatch.setattr(pydrake.geometry, "Meshcat", FakeMeshcat)
    with caplog.at_level(logging.WARNING, logger="nerfcbf_drake.teleop"):
        room1_teleop.start_meshcat("127.0.0.1")
        room1_teleop.start_meshcat("::1")
        assert not caplog.records
        room1_teleop.start_meshcat("*")
        room1_teleop.start_meshcat("192.168.1.20")
    assert opened == ["127.0.0.1", "::1", "*", "192.168.1.20"]
    assert "every interface (port 7000): anyone who can reach" in caplog.text
    assert "192.168.1.20" in caplog.text and "drive the robot" in caplog.text
    assert room1_teleop.parse_args(["--meshcat-host", "*"]).meshcat_host == "*"


def test_shipped_suites_load():
    for name in ("full", "paper", "trust"):
        suite = load_suite(name)
        assert isinstance(suite, SuiteConfig) and suite.parts


def test_every_documented_config_and_replay_loads_and_validates():
    """The campaign configs and episode replays committed under docs/ load with the loader
    (written by Drake's yaml_dump_typed before it) and make valid runs."""
    from pathlib import Path

    docs = Path(__file__).resolve().parent.parent / "docs" / "campaign_results"
    configs = sorted(docs.glob("**/config.yaml"))
    replays = sorted(docs.glob("**/replay/*.yaml"))
    assert configs and len(replays) > 100
    for path in configs:
        load_campaign_config(path).validate()
    for path in replays:
        load_config(path).validate()
