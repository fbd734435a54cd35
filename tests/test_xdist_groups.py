"""`make test` runs `pytest -n 2 --dist loadgroup`, and conftest puts every test that uses a module-scoped fixture
into its module's `xdist_group`, so that a trained model or an MJX rollout built by such a fixture is built on one
worker instead of on both. This checks that the grouping really happens with the pinned pytest / xdist pair
(xdist 3.8 under pytest 9 silently ignores the groups)."""

import pathlib
import re
import subprocess
import sys
import textwrap


def test_tests_sharing_a_module_fixture_run_on_one_worker(tmp_path):
    (tmp_path / "conftest.py").write_text((pathlib.Path(__file__).parent / "conftest.py").read_text())
    (tmp_path / "test_shared.py").write_text(textwrap.dedent("""
        import pytest

        @pytest.fixture(scope="module")
        def built():
            return 1

        @pytest.mark.parametrize("i", range(6))
        def test_uses_the_fixture(built, i):
            assert built == 1

        @pytest.mark.parametrize("i", range(6))
        def test_free(i):
            pass
    """))
    done = subprocess.run([sys.executable, "-m", "pytest", "-n", "2", "--dist", "loadgroup", "-v", "-p",
                           "no:cacheprovider", "test_shared.py"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    ran = re.findall(r"\[(gw\d)\].*PASSED test_shared.py::(test_\w+)\[(\d)\](@\S+)?", done.stdout)
    assert len(ran) == 12, done.stdout
    grouped = {(worker, group) for worker, name, _, group in ran if name == "test_uses_the_fixture"}
    assert len(grouped) == 1 and next(iter(grouped))[1] == "@test_shared", done.stdout
    assert all(not group for _, name, _, group in ran if name == "test_free")
