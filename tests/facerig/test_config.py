"""TOML configs: unknown keys and wrong types are errors naming the file and the key."""

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from facerig.config import dump_toml, from_table, read_toml, to_table
from facerig.errors import ConfigError
from facerig.runtime.config import ServeConfig, load_serve_config

CONFIGS = Path(__file__).parents[2] / "configs"


@dataclass(frozen=True)
class Inner:
    rate: float = 1.0
    names: tuple[str, ...] = ()


@dataclass(frozen=True)
class Outer:
    title: str
    inner: Inner = field(default_factory=Inner)
    count: int = 3

    def validate(self):
        if self.count < 0:
            raise ValueError("count: must be >= 0")


def test_builds_nested_dataclass_and_converts_ints_to_floats():
    obj = from_table(Outer, {"title": "x", "inner": {"rate": 2, "names": ["a"]}}, "f.toml")
    assert obj == Outer("x", Inner(2.0, ("a",)))
    assert isinstance(obj.inner.rate, float)


@pytest.mark.parametrize(
    "table, message",
    [
        ({"title": "x", "colour": 1}, "f.toml: colour: unknown key"),
        ({"title": "x", "inner": {"rat": 1}}, "f.toml: inner.rat: unknown key"),
        ({"title": 3}, "f.toml: title: expected a string"),
        ({"title": "x", "inner": {"rate": "fast"}}, "f.toml: inner.rate: expected a number"),
        ({"title": "x", "inner": {"rate": float("nan")}}, "f.toml: inner.rate: expected a finite number"),
        ({"title": "x", "count": True}, "f.toml: count: expected an integer"),
        ({"title": "x", "count": -1}, "f.toml: count: must be >= 0"),
        ({}, "f.toml: title: missing"),
        ({"title": "x", "inner": {"names": [1]}}, r"f.toml: inner.names\[0\]: expected a string"),
    ],
)
def test_errors_name_file_and_key(table, message):
    with pytest.raises(ConfigError, match=message):
        from_table(Outer, table, "f.toml")


def test_read_toml_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("fps = = 3\n")
    with pytest.raises(ConfigError, match="bad.toml: invalid TOML"):
        read_toml(bad)
    with pytest.raises(ConfigError, match="nope.toml: no such file"):
        read_toml(tmp_path / "nope.toml")
    bad.write_bytes(b'name = "\xba"\n')  # found by the fuzz campaign: was a UnicodeDecodeError traceback
    with pytest.raises(ConfigError, match="bad.toml: not UTF-8 text"):
        read_toml(bad)


def test_dump_round_trips():
    obj = Outer("t", Inner(0.5, ("a", "b")), 7)
    text = dump_toml(to_table(obj))
    path = Path("x.toml")
    import tomllib

    assert from_table(Outer, tomllib.loads(text), str(path)) == obj


def test_shipped_serve_config_documents_the_defaults():
    assert load_serve_config(CONFIGS / "serve.toml") == ServeConfig()


def test_serve_config_rejects_bad_values(tmp_path):
    p = tmp_path / "serve.toml"
    p.write_text("fps = 0\n")
    with pytest.raises(ConfigError, match="serve.toml: fps: must be in"):
        load_serve_config(p)
    p.write_text("[sinks]\nqueue_size = 0\n")
    with pytest.raises(ConfigError, match="serve.toml: sinks.queue_size: must be at least 1"):
        load_serve_config(p)
    p.write_text("[endpoints]\nosc = 9000\n")
    with pytest.raises(ConfigError, match="serve.toml: endpoints.osc: expected a string"):
        load_serve_config(p)


@pytest.mark.parametrize("value,beyond", [
    ("127.0.0.1:9000", False), ("localhost:9000", False), ("[::1]:9000", False), ("tcp://127.0.0.1:5556", False),
    ("0.0.0.0:9000", True), ("tcp://*:5556", True), ("[::]:9000", True), ("192.168.1.20:9000", True),
    ("show-pc.local:9000", True), ("tcp://10.0.0.2:5557", True),
])
def test_listening_endpoints_beyond_loopback_are_recognised(value, beyond):
    from facerig.runtime.config import beyond_loopback

    assert beyond_loopback(value) is beyond


def test_the_defaults_expose_nothing_and_a_wildcard_is_named():
    import dataclasses

    from facerig.runtime.config import EndpointsConfig, exposed_endpoints

    assert exposed_endpoints(EndpointsConfig()) == {}
    cfg = dataclasses.replace(EndpointsConfig(), osc="0.0.0.0:9000", zmq_out="tcp://*:5556", vmc_out="10.0.0.9:39539")
    assert exposed_endpoints(cfg) == {"osc": "0.0.0.0:9000", "zmq_out": "tcp://*:5556"}  # vmc_out sends, never listens
