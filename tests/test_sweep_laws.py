"""`dstr sweep --law LIST`: adaptive laws side by side on the same grid and seeds.

Each law's rows are the runs of that law's own system (``build_system(cfg, law=...)``), number
for number; every row carries its law; without laws the sweep's output is what it was; bad law
names and missing parameters exit 2 naming the key; the comparison plots are written."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from controller.laws import LAWS
from dstr.cmd_montecarlo import MC_CSV_COLUMNS
from dstr.cmd_sweep import CSV_COLUMNS, write_csv
from dstr.cmd_sweep_laws import LAW_CSV_COLUMNS, law_mc_csv_columns
from dstr.config import load_config
from study.montecarlo import grid_points, run_points
from study.sampled import run_single
from study.sweep import clean_json, run_sweep
from study.system import build_system
from tests.conftest import ROOT, dstr_main

DEFAULT = ROOT / "configs" / "default.toml"
ROHRS = ROOT / "configs" / "rohrs.toml"


def _ok(r) -> dict:
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _csv(path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.reader(fh))


def test_each_laws_rows_are_the_runs_of_that_laws_system(seed_cfg, tmp_path):
    out = tmp_path / "laws"
    r = dstr_main("sweep", "--config", DEFAULT, "--law", "sigma,projection", "--h", "0.01,0.02", "--tau", "0,0.01",
                  "--duration", "4", "--no-boundaries", "--out", out, "--json", "-")
    d = _ok(r)
    assert d["laws"] == ["sigma", "projection"]
    assert d["law_params"] == {"sigma": {"sigma": 0.1}, "projection": {"th_max": 4.0}}
    assert [row["law"] for row in d["runs"]] == ["sigma"] * 4 + ["projection"] * 4
    for law in d["laws"]:
        sys_ = build_system(seed_cfg, law=law)
        assert sys_.design.law.name == law
        rows = [row for row in d["runs"] if row["law"] == law]
        assert [(row["h"], row["tau"]) for row in rows] == [(0.01, 0.0), (0.01, 0.01), (0.02, 0.0), (0.02, 0.01)]
        for row in rows:
            m = run_single(sys_, row["h"], row["tau"], 4.0).metrics
            assert not m.diverged and row["diverged"] is False and row["diverged_fraction"] == 0.0
            assert (row["steps"], row["tail_rms_e1"], row["max_dV"], row["sum_pos_dV"], row["V0"], row["VT"]) == \
                   (m.steps, m.tail_rms_e1, m.max_dV, m.sum_pos_dV, m.V0, m.VT)
            assert row["theta_final"] == [float(v) for v in m.theta_final]
            assert row["gain_error"] == float(np.max(np.abs(np.asarray(m.theta_final) - sys_.theta_star)))
    tails = {row["law"]: row["tail_rms_e1"] for row in d["runs"] if (row["h"], row["tau"]) == (0.01, 0.0)}
    assert tails["sigma"] != tails["projection"]  # two laws, two results
    assert set(d["by_law"]) == {"sigma", "projection"} and d["by_law"]["sigma"]["boundaries"] == {}
    # the CSV: the law first, the sweep's columns, the gain error; one line per law and point
    lines = _csv(out / "sweep.csv")
    assert tuple(lines[0]) == LAW_CSV_COLUMNS == ("law", *CSV_COLUMNS, "gain_error")
    assert [ln[0] for ln in lines[1:]] == ["sigma"] * 4 + ["projection"] * 4
    assert [float(ln[-1]) for ln in lines[1:]] == [row["gain_error"] for row in d["runs"]]
    # the table: one block per law, in the order given, then the laws side by side
    err = r.stderr
    i, j, k = (err.index("law sigma (sigma = 0.1):"), err.index("law projection (th_max = 4):"),
               err.index("laws side by side:"))
    assert i < j < k and "gain_error" in err[i:j]
    # the plots compare the laws (the single-law plots are not drawn)
    for name in ("laws_vs_h.png", "laws_vs_tau.png"):
        assert (out / name).stat().st_size > 10_000, name
    assert d["plots"] == [str(out / "laws_vs_h.png"), str(out / "laws_vs_tau.png")]
    assert not (out / "heatmap_tail_rms_e1.png").exists()
    assert json.loads((out / "sweep.json").read_text())["runs"] == d["runs"]


def test_without_laws_the_sweep_is_what_it_was(seed_cfg, tmp_path):
    out = tmp_path / "plain"
    r = dstr_main("sweep", "--config", DEFAULT, "--h", "0.01,0.02", "--tau", "0", "--duration", "4",
                  "--no-boundaries", "--no-plots", "--out", out, "--json", "-")
    d = _ok(r)
    res = run_sweep(build_system(seed_cfg), (0.01, 0.02), (0.0,), 4.0, boundaries=False)
    assert d["runs"] == json.loads(json.dumps(clean_json(res.to_json())["runs"]))
    assert "laws" not in d and all("law" not in row for row in d["runs"])
    write_csv(tmp_path / "expected.csv", res)
    assert (out / "sweep.csv").read_text() == (tmp_path / "expected.csv").read_text()
    assert tuple(_csv(out / "sweep.csv")[0]) == CSV_COLUMNS
    assert sorted(p.name for p in out.iterdir()) == ["sweep.csv", "sweep.json"]
    assert r.stderr.startswith("sweep: 2 h x 1 tau") and "law " not in r.stderr
    # --law with the config's own law: the same numbers, with the law and its two figures added
    d2 = _ok(dstr_main("sweep", "--config", DEFAULT, "--law", "plain", "--h", "0.01,0.02", "--tau", "0",
                       "--duration", "4", "--no-boundaries", "--no-plots", "--out", tmp_path / "one", "--json", "-"))
    assert [row.pop("law") for row in d2["runs"]] == ["plain", "plain"]
    assert [(row.pop("diverged_fraction"), row.pop("gain_error") > 0) for row in d2["runs"]] == [(0.0, True)] * 2
    assert d2["runs"] == d["runs"]


def test_the_config_key_and_the_flag(tmp_path):
    path = tmp_path / "laws.toml"
    path.write_text(DEFAULT.read_text() + '\n[sweep]\nlaws = ["plain", "e_mod"]\n', encoding="utf-8")
    args = ("--h", "0.02", "--tau", "0", "--duration", "2", "--no-boundaries", "--no-plots", "--json", "-")
    d = _ok(dstr_main("sweep", "--config", path, "--out", tmp_path / "a", *args))
    assert [row["law"] for row in d["runs"]] == ["plain", "e_mod"] and d["law_params"]["e_mod"] == {"mu": 1.0}
    d = _ok(dstr_main("sweep", "--config", path, "--law", "e_mod,e_mod", "--out", tmp_path / "b", *args))
    assert [row["law"] for row in d["runs"]] == ["e_mod"]  # the flag replaces the key; each law once
    assert load_config(DEFAULT).sweep.laws == ()  # shipped configs: the config's own law only


@pytest.mark.parametrize("toml, law, msg", [
    (None, "plain,foo", "--law: sweep.laws: unknown law 'foo'; the laws are " + ", ".join(LAWS)),
    ('[sweep]\nlaws = ["plain", "bogus"]\n', None, "sweep.laws: unknown law 'bogus'; the laws are " + ", ".join(LAWS)),
    ('[adaptation]\nlaw = "plain"\n', "plain,sigma",
     "--law: sweep.laws: law 'sigma': adaptation.sigma.sigma must be finite and > 0 for law = 'sigma', got 0.0"),
    ('[adaptation.switching_sigma]\nsigma = 0.5\n', "switching_sigma",
     "adaptation.switching_sigma.m0 must be finite and > 0"),
    ('[adaptation]\ntheta0 = [3.0, 3.0, 3.0]\n[adaptation.projection]\nth_max = 4.0\n', "projection",
     "adaptation.projection.th_max = 4.0 is below |adaptation.theta0|"),
])
def test_bad_laws_exit_2_naming_the_key(tmp_path, toml, law, msg):
    argv = ["sweep", "--out", tmp_path / "o", "--duration", "2", "--no-plots", "--no-boundaries"]
    if toml is not None:
        (tmp_path / "c.toml").write_text(toml, encoding="utf-8")
        argv += ["--config", tmp_path / "c.toml"]
    if law is not None:
        argv += ["--law", law]
    r = dstr_main(*argv)
    assert r.returncode == 2 and msg in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()  # nothing ran, nothing was written


def test_rohrs_plain_diverges_projection_does_not(tmp_path):
    # T = 25 s: the plain law diverges at t = 21.7 s (h = 1 ms) on the full 60 s too
    d = _ok(dstr_main("sweep", "--config", ROHRS, "--law", "plain,projection", "--h", "0.001", "--tau", "0",
                      "--duration", "25", "--no-boundaries", "--no-plots", "--out", tmp_path, "--json", "-"))
    plain, proj = d["runs"]
    assert (plain["law"], proj["law"]) == ("plain", "projection")
    assert plain["diverged"] is True and plain["diverged_fraction"] == 1.0 and plain["gain_error"] is None
    assert 21.5 < plain["steps"] * 1e-3 < 22.0
    assert proj["diverged"] is False and proj["diverged_fraction"] == 0.0 and proj["steps"] == 25_001
    assert np.linalg.norm(proj["theta_final"]) <= 4.0 + 1e-12  # the ball |th| <= th_max
    assert proj["tail_rms_e1"] < 0.2 and proj["gain_error"] < 3.0


def test_monte_carlo_over_laws(seed_cfg, tmp_path):
    out = tmp_path / "mc"
    r = dstr_main("sweep", "--config", DEFAULT, "--law", "plain,sigma", "--h", "0.01", "--tau", "0",
                  "--jitter", "0,0.004", "--seeds", "2", "--duration", "3", "--no-boundaries", "--out", out,
                  "--json", "-")
    d = _ok(r)
    assert d["monte_carlo"] is True and d["laws"] == ["plain", "sigma"] and d["seeds"] == 2
    pts = grid_points([0.01], [0.0], [0.0, 0.004])
    for law in d["laws"]:
        want = [clean_json({"law": law, **s.as_dict()})
                for s in run_points(build_system(seed_cfg, law=law), pts, 2, 3.0)]
        assert [row for row in d["points"] if row["law"] == law] == json.loads(json.dumps(want))
    lines = _csv(out / "montecarlo.csv")
    assert tuple(lines[0]) == law_mc_csv_columns() == ("law", *MC_CSV_COLUMNS)
    assert [ln[0] for ln in lines[1:]] == ["plain", "plain", "sigma", "sigma"]
    assert r.stderr.index("law plain:") < r.stderr.index("law sigma (sigma = 0.1):") < \
           r.stderr.index("diverged fraction of the seeds:")
    assert d["plots"] == [str(out / "laws_vs_jitter.png")] and (out / "laws_vs_jitter.png").stat().st_size > 10_000
