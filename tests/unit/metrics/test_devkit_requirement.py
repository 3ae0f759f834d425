"""The devkit exactness tests skip without the devkit, with a reason, and fail instead where TOPOGPT_REQUIRE_DEVKIT=1.

CI (.ci/run) sets the switch, so a broken devkit install cannot pass CI by skipping its oracle tests.
"""

import sys

import devkit_oracle
import pytest

pytest_plugins = ["pytester"]

EVALUATE = "openlanev2.centerline.evaluation.evaluate"


@pytest.fixture
def broken_devkit(monkeypatch):
    """The devkit's evaluation module fails to import (as after a failed or partial install): its reason."""
    monkeypatch.setitem(sys.modules, EVALUATE, None)  # `import` raises ImportError
    kit, why = devkit_oracle.load_devkit()
    assert kit is None and EVALUATE in why
    return why


@pytest.mark.parametrize("value", [None, "", "0"])
def test_without_the_switch_a_missing_devkit_skips_with_its_reason(broken_devkit, devkit_missing, monkeypatch, value):
    if value is None:
        monkeypatch.delenv("TOPOGPT_REQUIRE_DEVKIT", raising=False)
    else:
        monkeypatch.setenv("TOPOGPT_REQUIRE_DEVKIT", value)
    with pytest.raises(pytest.skip.Exception, match="devkit not importable"):
        devkit_missing(broken_devkit)


def test_with_the_switch_a_missing_devkit_fails(broken_devkit, devkit_missing, monkeypatch):
    monkeypatch.setenv("TOPOGPT_REQUIRE_DEVKIT", "1")
    with pytest.raises(pytest.fail.Exception, match="TOPOGPT_REQUIRE_DEVKIT=1, but OpenLane-V2 devkit not importable"):
        devkit_missing(broken_devkit)


MARKED = """
import pytest

@pytest.fixture
def expensive():
    raise AssertionError("built although the devkit is missing")

pytestmark = pytest.mark.devkit("OpenLane-V2 devkit not importable (ImportError: test)")

def test_exact(expensive):
    pass
"""


@pytest.mark.parametrize(("switch", "outcome"), [("0", "skipped"), ("1", "errors")])  # errors: failed in set-up
def test_the_devkit_mark_skips_or_fails_before_fixtures(pytester, monkeypatch, switch, outcome):
    monkeypatch.setenv("TOPOGPT_REQUIRE_DEVKIT", switch)
    monkeypatch.setenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD", "1")  # the inner session needs only our conftest
    pytester.makepyfile(test_marked=MARKED)
    result = pytester.runpytest_inprocess("-p", "tests.conftest", "-rsE", "--strict-markers")
    result.assert_outcomes(**{outcome: 1})
    result.stdout.fnmatch_lines(["*OpenLane-V2 devkit not importable (ImportError: test)*"])
