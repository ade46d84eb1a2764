"""The robot's TOML config: every key checked, one clear error naming a bad one."""

from pathlib import Path

import pytest

from controller.cli.config import ConfigError, apply_env, apply_flags, load_config, parse_config

GOOD = """
[driver]
kind = "nomad200"
port = "/dev/ttyUSB0"
baud = 9600

[sim]
map = "corridor"
seed = 3

[robot]
id = "nomad-1"
policy = "policies/wall.policy"

[mqtt]
url = "mqtts://broker.example:8883"
username = "nomad-1"
password = "from-file"
trust = ["keys/operator.pub"]

[mqtt.tls]
ca = "/etc/nomad-learn/ca.crt"

[learn]
task = "wall-following"
method = "ttd"
out = "runs"
"""


def test_a_good_config_is_read_with_paths_relative_to_the_file(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(GOOD)
    config = load_config(path)
    assert config.driver.kind == "nomad200" and config.driver.baud == 9600
    assert config.sim.map == "corridor" and config.sim.seed == 3
    assert config.robot.policy == tmp_path / "policies/wall.policy"
    assert config.mqtt.trust == (tmp_path / "keys/operator.pub",)
    assert config.mqtt.tls.ca == Path("/etc/nomad-learn/ca.crt")
    assert config.learn.method == "ttd" and config.learn.out == tmp_path / "runs"


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("[driver]\nprot = 'x'\n", ["[driver]", "'prot'"]),
        ("[driver]\nbaud = 'fast'\n", ["[driver] baud", "integer", "'fast'"]),
        ("[driver]\nkind = 'roomba'\n", ["[driver] kind", "'roomba'"]),
        ("[sim]\nseed = -1\n", ["[sim] seed"]),
        ("[robto]\nid = 'x'\n", ["[robto]"]),
        ("[mqtt]\ntrust = 5\n", ["[mqtt] trust"]),
        ("[mqtt.tls]\ncert = 3\n", ["[mqtt.tls] cert"]),
        ("[learn]\ntask = 'dancing'\n", ["[learn] task", "'dancing'"]),
        # The driver programs its own sensor mask: there is no option to get wrong.
        ("[driver]\nmask = '00 00 ff ff ff 00 00'\n", ["[driver]", "unknown key 'mask'"]),
        ("[driver\n", ["not valid TOML"]),
        ("[driver]\nwatchdog_s = 0\n", ["[driver] watchdog_s", "[1, 255]", "got 0"]),
        ("[driver]\nwatchdog_s = 256\n", ["[driver] watchdog_s", "got 256"]),
        ("[driver]\nwatchdog_s = 1.5\n", ["[driver] watchdog_s", "whole seconds"]),
        ("[sim]\nplace = 'no'\n", ["[sim] place"]),
    ],
)
def test_a_bad_key_gets_one_clear_error_naming_it(text: str, names: list[str]) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_config(text, source="robot.toml")
    message = str(exc.value)
    assert "\n" not in message and message.startswith("robot.toml")
    for name in names:
        assert name in message


def test_flags_override_the_file_and_env_overrides_the_login(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(GOOD)
    config = apply_flags(load_config(path), {"port": "/dev/ttyS1", "map": "door", "seed": None})
    assert config.driver.port == "/dev/ttyS1" and config.sim.map == "door"
    assert config.sim.seed == 3  # a flag not given leaves the file's value
    config = apply_env(config, {"MQTT_USERNAME": "ops", "MQTT_PASSWORD": "from-env"})
    assert config.mqtt.username == "ops" and config.mqtt.password == "from-env"
    assert "from-env" not in repr(config)


def test_a_password_is_never_taken_from_the_command_line() -> None:
    with pytest.raises(ConfigError, match="--mqtt"):
        apply_flags(load_config(None), {"mqtt": "mqtt://robot:secret@broker:1883"})


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_the_shipped_example_config_is_valid() -> None:
    example = Path(__file__).parents[3] / "deploy" / "robot.example.toml"
    config = load_config(example)
    assert config.driver.kind == "nomad200" and config.driver.port == "/dev/ttyUSB0"
    assert config.mqtt.url is not None and config.mqtt.url.startswith("mqtts://")
    assert config.mqtt.password is None  # the example keeps the password out of the file


def test_the_watchdog_takes_its_whole_range_and_place_can_be_switched_off() -> None:
    for seconds in (1, 255):
        config = parse_config(f"[driver]\nwatchdog_s = {seconds}\n", source="robot.toml")
        assert config.driver.watchdog_s == seconds
    config = parse_config("[sim]\nplace = false\n", source="robot.toml")
    assert config.sim.place is False
    assert apply_flags(parse_config("", source="x"), {"no_place": True}).sim.place is False
    assert apply_flags(parse_config("", source="x"), {"no_place": False}).sim.place is True
