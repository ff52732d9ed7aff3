"""Plugin discovery: built-ins through entry points, a fake installed distribution, broken plugins."""

import importlib.metadata as md
import subprocess
import sys
from pathlib import Path

import pytest

from facerig.errors import PluginError
from facerig.registry import CONTROLLERS, REGIONS, SINKS, Registry

FAKE_SITE = Path(__file__).parents[1] / "fixtures" / "fake_site"


@pytest.fixture
def fake_registry(monkeypatch):
    monkeypatch.syspath_prepend(str(FAKE_SITE))

    def entry_points():
        return [ep for d in md.distributions(path=[str(FAKE_SITE)]) for ep in d.entry_points]

    return Registry(entry_points)


def test_builtins_are_registered_through_entry_points():
    reg = Registry()
    assert "pca" in reg.names(REGIONS)
    assert {"osc", "zmq_sub", "zmq_pull"} <= set(reg.names(CONTROLLERS))
    assert "zmq" in reg.names(SINKS)
    for info in reg.all():
        if info.name in {"pca", "osc", "zmq"}:
            assert info.distribution == "facerig"


def test_fake_distribution_is_discovered(fake_registry):
    infos = {i.name: i for i in fake_registry.all()}
    assert infos["fake_region"].ok
    assert infos["fake_region"].distribution == "facerig-fake-plugins"
    assert infos["fake_region"].version == "1.0"
    assert fake_registry.get(REGIONS, "fake_region").__name__ == "FakeRegion"
    assert fake_registry.get(SINKS, "fake_sink").__name__ == "FakeSink"


def test_broken_plugins_are_reported_not_fatal(fake_registry):
    infos = {i.name: i for i in fake_registry.all()}
    assert "ImportError" in infos["broken_import"].error
    assert "not installed" in infos["broken_import"].error
    assert "not a subclass" in infos["not_a_model"].error
    assert "DoesNotExist" in infos["missing_attr"].error
    with pytest.raises(PluginError, match="broken_import.*facerig-fake-plugins.*broken"):
        fake_registry.get(REGIONS, "broken_import")
    with pytest.raises(PluginError, match="no facerig.regions plugin named 'nope'"):
        fake_registry.get(REGIONS, "nope")


def _run(code: str, extra_path: str = "") -> subprocess.CompletedProcess:
    env_path = f"{extra_path}" if extra_path else ""
    import os

    env = dict(os.environ)
    if env_path:
        env["PYTHONPATH"] = env_path + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)


def test_facerig_plugins_lists_everything_without_heavy_imports():
    code = (
        "import sys\n"
        "from facerig.cli.main import main\n"
        "rc = main(['plugins'])\n"
        "heavy = [m for m in ('torch', 'moderngl', 'zmq', 'mediapipe') if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
        "sys.exit(rc)\n"
    )
    res = _run(code, str(FAKE_SITE))
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert "HEAVY []" in out
    for name in ("pca", "osc", "zmq_sub", "zmq_pull", "zmq", "fake_region", "fake_sink"):
        assert f"  {name} " in out
    assert "broken_import" in out and "ERROR" in out
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ")}
    assert lines["pca"].endswith("ok, trainable") and lines["fake_linear"].endswith("ok, trainable")
    assert lines["fake_region"].endswith("ok, not trainable")  # it has no from_training hook
