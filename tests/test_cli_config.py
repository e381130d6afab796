"""Config loading and `dstr continuous` through the real console script."""

import json
import subprocess
import sys

import pytest

from dstr.cli import main
from dstr.config import ConfigError, load_config
from tests.conftest import ROOT

DEFAULT = (ROOT / "configs" / "default.toml").read_text()


def dstr(*args, cwd=ROOT, timeout=120):
    return subprocess.run([sys.executable, "-m", "dstr", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def test_continuous_json():
    p = dstr("continuous", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for k in ("theta_star", "theta_final", "tail_rms_e1", "max_dV"):
        assert k in out
    assert abs(out["tail_rms_e1"] - 0.066983942) < 1e-8
    assert out["max_dV"] <= 0


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda s: s.replace("\n[plant]\n", "\n[plant]\nbogus = 1\n"), "unknown key plant.bogus"),
        (lambda s: s.replace("zeta = 0.8", "zeta = -0.8"), "not Hurwitz"),
        (lambda s: s.replace("b = 1.4", "b = 0.0"), "plant.b must be nonzero"),
        (lambda s: s.replace("[0.0, 0.0, 5.0]]", "[0.0, 0.0, -5.0]]"), "adaptation.Gamma must be positive definite"),
        (lambda s: s.replace("wn = 2.0", 'wn = "two"'), "reference_model.wn must be a number"),
        (lambda s: s.replace("h = 0.001 ", "h = -0.001 "), "simulation.h must be > 0"),
        (lambda s: s.replace("tau = 0.0 ", "tau = -1.0 "), "simulation.tau must be >= 0"),
        (lambda s: s.replace('kind = "zenoh"', 'kind = "carrier-pigeon"'), "transport.kind must be one of"),
        (lambda s: s + "\n[run]\nspin_s = -1e-4\n", "run.spin_s must be a finite time >= 0"),
        (lambda s: s + "\n[run]\nphase_fraction = 1.5\n", "run.phase_fraction must be in [0, 1)"),
    ],
)
def test_bad_config_exit_2_names_the_problem(tmp_path, capsys, edit, needle):
    bad = edit(DEFAULT)
    assert bad != DEFAULT, "edit did not apply"
    f = tmp_path / "bad.toml"
    f.write_text(bad)
    with pytest.raises(ConfigError) as ei:
        load_config(f)
    assert needle in str(ei.value), str(ei.value)
    # the console command's path, in process (tests/test_bad_input.py runs the real console script)
    code = main(["continuous", "--config", str(f)])
    err = capsys.readouterr().err
    assert code == 2, (code, err)
    assert needle in err and len(err.strip().splitlines()) == 1, err


def test_missing_config_file(tmp_path):
    p = dstr("continuous", "--config", str(tmp_path / "nope.toml"))
    assert p.returncode == 2 and "config file not found" in p.stderr, p.stderr


def test_every_shipped_config_loads():
    files = sorted((ROOT / "configs").glob("*.toml"))
    assert files
    for f in files:
        load_config(f)


def test_controller_never_imports_plant_sim_nor_plant_coefficients():
    """The theorem's information structure: the controller knows sgn(b), never a0, a1 or |b|."""
    import ast

    for path in (ROOT / "controller").rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            for n in names:
                assert not n.startswith("plant_sim"), f"{path} imports {n}"
                assert not n.startswith("dstr"), f"{path} imports {n} (the composition root)"
        for forbidden in ("a0", "a1", "theta_star"):
            assert forbidden not in {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}, (path, forbidden)
    # and at run time: importing the controller does not load plant_sim
    code = "import sys, controller, controller.kernel, controller.design; print('plant_sim' in sys.modules)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.stdout.strip() == "False", p.stdout + p.stderr
