"""The suite refuses to run a test without exactly one tier marker (tests/conftest.py),
so `scripts/test --fast` and every other marker expression see the whole suite."""

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]
pytestmark = pytest.mark.unit

CONFTEST = (Path(__file__).parent / "conftest.py").read_text()
INI = "[pytest]\nasyncio_mode = auto\nmarkers =\n" + "".join(
    f"    {name}: a tier\n" for name in ("unit", "sockets", "system", "browser", "training", "slow")
)


@pytest.mark.parametrize(
    ("body", "refused"),
    [
        ("import pytest\npytestmark = pytest.mark.unit\ndef test_a(): pass\n", None),
        ("def test_a(): pass\n", "test_a: no tier"),
        ("import pytest\npytestmark = pytest.mark.unit\n@pytest.mark.sockets\ndef test_a(): pass\n", "test_a: sockets, unit"),
        ("import pytest\npytestmark = pytest.mark.unit\ndef test_a(server): pass\n", "unit, but it uses a server fixture"),
    ],
)
def test_a_test_without_exactly_one_tier_is_refused(pytester, body, refused):
    pytester.makeini(INI)
    pytester.makeconftest(CONFTEST)
    pytester.makepyfile(test_sample=body)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    if refused is None:
        assert result.ret == 0, result.stdout.str()
    else:
        assert result.ret != 0
        assert refused in result.stderr.str() + result.stdout.str()
