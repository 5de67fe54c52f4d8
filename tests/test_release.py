"""The release: the sdist and wheel build, the wheel installs into a fresh virtual environment,
and the command line it installs solves the shipped problem."""

import json
import os
import subprocess
import sys
import sysconfig
import tarfile
import tomllib
import zipfile

import pytest

from conftest import ROOT, SHIPPED_BAL


def _run(cmd, **kwargs):
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=600, **kwargs)
    assert done.returncode == 0, f"{cmd} failed:\n{done.stdout}\n{done.stderr}"
    return done


@pytest.mark.slow
def test_wheel_installs_into_a_fresh_venv_and_its_command_line_solves(tmp_path):
    pytest.importorskip("build", reason="the 'build' package (in the test extra) builds the release")
    from packaging.requirements import Requirement  # a dependency of pytest and build

    dist = tmp_path / "dist"
    # The sdist, then the wheel from the unpacked sdist (so the sdist is complete, and nothing
    # is written into this checkout but the egg-info), with the setuptools of this environment
    # (the test extra asks for >= 77), so that the build needs no network.
    _run([sys.executable, "-m", "build", "--no-isolation", "--outdir", dist, ROOT])
    wheels, sdists = sorted(dist.glob("jaxba-*.whl")), sorted(dist.glob("jaxba-*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, sorted(p.name for p in dist.iterdir())
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    with zipfile.ZipFile(wheels[0]) as wheel:
        names = wheel.namelist()
        metadata = wheel.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    # The environment below lends the dependencies, so check here that the wheel declares them.
    requires = {Requirement(line.split(":", 1)[1]) for line in metadata.splitlines()
                if line.startswith("Requires-Dist:") and "extra ==" not in line}
    declared = {Requirement(d) for d in project["dependencies"]}
    assert {(r.name, r.specifier) for r in requires} == {(d.name, d.specifier) for d in declared}, requires
    assert "License-Expression: Apache-2.0" in metadata
    assert "jaxba/__init__.py" in names and "jaxba/colmap/__init__.py" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), names
    assert not any(n.startswith(("tests/", "data/", "bench/")) for n in names)
    with tarfile.open(sdists[0]) as sdist:
        assert any(n.endswith("/LICENSE") for n in sdist.getnames())

    # A fresh environment that gets jaxba only from the wheel. Its dependencies come from the
    # environment running the tests (a path entry, whose own .pth files, the editable install of
    # this checkout among them, Python does not process), so that nothing is downloaded.
    env_dir = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", env_dir])
    python = env_dir / "bin" / "python"
    site_dir = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    with open(os.path.join(site_dir, "test-dependencies.pth"), "w") as f:
        f.write("\n".join(sorted(deps)) + "\n")
    _run([python, "-m", "pip", "install", "--no-deps", "--no-index", "--quiet", wheels[0]])

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = _run([python, "-c", "import jaxba; print(jaxba.__file__, jaxba.__version__)"], cwd=tmp_path, env=env)
    location, version = where.stdout.split()
    assert location.startswith(str(env_dir)), location  # the installed copy, not this checkout
    assert version == project["version"]
    jaxba_cli = env_dir / "bin" / "jaxba"
    assert _run([jaxba_cli, "--version"], cwd=tmp_path, env=env).stdout.strip() == f"jaxba {version}"
    solved = _run([jaxba_cli, "solve", SHIPPED_BAL, "--max-iterations", "3", "--json", "--quiet",
                   "--no-compilation-cache", "--output", tmp_path / "out"], cwd=tmp_path, env=env)
    summary = json.loads(solved.stdout)
    assert summary["final_cost"] < 0.1 * summary["initial_cost"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        os.path.basename(summary[k]) for k in ("output_bal", "output_ply", "output_cameras_ply"))
