"""The pytest plugin users get (``fta_hil.pytest_plugin``): registered as a ``pytest11`` entry
point, kept out of this suite, and the example a user copies (``examples/test_my_controller.py``)
passing when pytest runs it in a subprocess with the plugin loaded.

The child pytest gets ``-p no:fta_hil -p fta_hil.pytest_plugin``: the module by name, and the
entry point blocked, so it is loaded once whether or not this environment's install of fta-hil
has registered the entry point yet.
"""

from __future__ import annotations

import re
import shutil

import pytest

from fta_hil.errors import ConfigError
from fta_hil.pytest_plugin import fleet_argv
from tests.helpers import ROOT

pytest_plugins = ["pytester"]

_LOAD = ("-p", "no:fta_hil", "-p", "fta_hil.pytest_plugin", "-p", "no:cacheprovider", "-n", "0")


def test_the_entry_point_and_the_suites_block_are_in_pyproject() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    ep = re.search(r"\[project\.entry-points\.pytest11\]\n(.*?)\n", text)
    assert ep is not None and ep.group(1) == 'fta_hil = "fta_hil.pytest_plugin"'
    addopts = re.search(r'^addopts = "(.*)"$', text, re.M)
    assert addopts is not None and "-p no:fta_hil" in addopts.group(1)


def test_the_plugin_is_not_loaded_into_this_suite(request: pytest.FixtureRequest) -> None:
    pm = request.config.pluginmanager
    assert pm.is_blocked("fta_hil")
    assert pm.get_plugin("fta_hil") is None and pm.get_plugin("fta_hil.pytest_plugin") is None
    with pytest.raises(pytest.FixtureLookupError):
        request.getfixturevalue("fta_fleet")


def test_options_become_the_fleet_commands_arguments_and_unknown_ones_are_refused() -> None:
    assert fleet_argv({"agents": 8, "graph": "ring", "mode": "realtime", "speed_factor": 1,
                       "no_plots": True, "no_tlog": False, "lipschitz_agents": [0, 2],
                       "fault_kill": ["1@0.5", "2@1:1.5"]}) == [
        "--agents", "8", "--graph", "ring", "--mode", "realtime", "--speed-factor", "1",
        "--no-plots", "--lipschitz-agents", "0,2",
        "--fault-kill", "1@0.5", "--fault-kill", "2@1:1.5"]
    with pytest.raises(ConfigError, match=r"\['agnets', 'speed'\].*not options of fta-hil fleet"):
        fleet_argv({"agnets": 8, "speed": 1})
    with pytest.raises(ConfigError, match=r"'port_offset'.*picked free by the fixture"):
        fleet_argv({"port_offset": 3})
    with pytest.raises(ConfigError, match=r"'no_plots' = 'yes'.*True or False"):
        fleet_argv({"no_plots": "yes"})


def test_the_users_example_passes_through_the_plugin(pytester: pytest.Pytester) -> None:
    shutil.copy(ROOT / "examples" / "test_my_controller.py", pytester.path)
    pytester.makepyfile(test_refused="""
        import pytest
        from fta_hil.errors import ConfigError

        def test_a_bad_value_is_refused_before_anything_starts(fta_fleet):
            with pytest.raises(ConfigError, match="agents = 1 is not allowed"):
                fta_fleet(agents=1, graph="ring")
            with pytest.raises(ConfigError, match="--mode"):
                fta_fleet(mode="fast")
    """)
    res = pytester.runpytest_subprocess(*_LOAD, "-q", timeout=90)
    res.assert_outcomes(passed=2)
