"""An installed tool: `pip install .` (not editable) into a fresh venv, then `dstr` from any directory.

The venv gets this project as the wheel pip builds from the source tree, installed
without dependencies; the dependencies come from the test's own environment
through a ``.pth`` line (a full dependency install would download ~300 MB). The
editable install of the test environment is not visible there: a ``.pth`` path
line adds a directory, it does not run that directory's ``.pth`` files.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from tests.conftest import ROOT


def _pip_version() -> tuple[int, ...]:
    from importlib.metadata import version

    return tuple(int(p) for p in version("pip").split(".")[:2] if p.isdigit())


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("install")
    wheels = tmp / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "-w", str(wheels), str(ROOT)], check=True, capture_output=True, timeout=300)
    env_dir = tmp / "venv"
    # this environment's pip installs into the new venv (pip >= 22.3: --python), which then
    # needs no pip of its own (ensurepip takes seconds)
    own_pip = _pip_version() < (22, 3)
    venv.EnvBuilder(with_pip=own_pip).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "dstr-test-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    whl = next(wheels.glob("dstr-*.whl"))
    pip = [str(py), "-m", "pip"] if own_pip else [sys.executable, "-m", "pip", "--python", str(py)]
    subprocess.run([*pip, "install", "-q", "--no-deps", "--no-index", str(whl)],
                   check=True, capture_output=True, timeout=300)
    work = tmp / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return env_dir / "bin" / "dstr", work, env, site


def test_the_installed_package_is_not_the_checkout(installed):
    exe, work, env, site = installed
    p = subprocess.run([str(exe.parent / "python"), "-c", "import dstr, dstr.configs; print(dstr.__file__)"],
                       cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().startswith(site), p.stdout


def test_installed_configs_list_and_show(installed):
    exe, work, env, _ = installed
    p = subprocess.run([str(exe), "configs"], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    names = [ln.split()[0] for ln in p.stdout.splitlines() if ln and not ln.startswith("`")]
    assert {"default", "can", "inproc", "sweep"} <= set(names), p.stdout
    shown = subprocess.run([str(exe), "configs", "show", "can"], cwd=work, env=env, capture_output=True, text=True,
                           timeout=60)
    assert shown.returncode == 0 and shown.stdout == (ROOT / "configs" / "can.toml").read_text(), shown.stderr


def test_installed_dstr_run_from_any_directory_logs_to_its_logs(installed):
    """The seed example over Zenoh (shortened to 2 s), run from a directory that is not the clone."""
    exe, work, env, _ = installed
    p = subprocess.run([str(exe), "run", "--duration", "2", "--json"], cwd=work, env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    assert out["steps"] == 2001 and out["status"] == "complete", out
    log = Path(out["log"])
    log = log if log.is_absolute() else work / log
    assert log.is_file() and log.parent == work / "logs", out["log"]
    # a shipped config by name, and a copy of one as a file
    (work / "mine.toml").write_text(subprocess.run([str(exe), "configs", "show", "inproc"], cwd=work, env=env,
                                                   capture_output=True, text=True, timeout=60).stdout)
    for cfg in ("inproc", "mine.toml"):
        q = subprocess.run([str(exe), "run", "--config", cfg, "--duration", "1", "--no-log", "--json"], cwd=work,
                           env=env, capture_output=True, text=True, timeout=300)
        assert q.returncode == 0, q.stderr[-3000:]
        assert json.loads(q.stdout)["steps"] == 1001
