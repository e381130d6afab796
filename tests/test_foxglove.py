"""The Foxglove layout (recording/foxglove.py, docs/foxglove/dstr-layout.json): every plotted path
names a field that is in the log or that the layout's script publishes, the script carries the
config's design numbers, and `dstr report --foxglove-layout` writes the layout of the log's config."""

from __future__ import annotations

import json
import re

import numpy as np

from recording.foxglove import PLOTS, SCRIPT_TOPIC, layout, layout_json
from recording.mcaplog import SCHEMAS, TOPICS
from tests.conftest import ROOT, dstr_main


def _script(lay: dict) -> str:
    (node,) = lay["userNodes"].values()
    return node["sourceCode"]


def test_the_shipped_layout_is_the_default_configs(seed_sys):
    shipped = (ROOT / "docs" / "foxglove" / "dstr-layout.json").read_text()
    assert shipped == layout_json(seed_sys, "the shipped config default")


def test_every_plotted_path_is_a_logged_field_or_one_the_script_publishes(seed_sys):
    lay = layout(seed_sys, "x")
    src = _script(lay)
    out_type = re.search(r"type Out = \{(.*?)\};", src, re.S).group(1)
    published = set(re.findall(r"(\w+)\??: number", out_type))
    key_of = {v: k for k, v in TOPICS.items()}
    paths = [p["value"] for cfg in lay["configById"].values() for p in cfg["paths"]]
    assert len(paths) == sum(len(s) for _, _, s in PLOTS) == 13
    for path in paths:
        topic, fld = path.rsplit(".", 1)
        if topic == SCRIPT_TOPIC:
            assert fld in published, path
        else:
            assert fld in SCHEMAS[key_of[topic]]["properties"], path
    # the script reads only fields the loop's channels carry
    for ch, fields in (("a", "meas"), ("b", "act"), ("c", "tele")):
        for fld in set(re.findall(rf"\b{ch}\.(\w+)", src)):
            assert fld in SCHEMAS[fields]["properties"], (ch, fld)
    assert set(lay["configById"]) == set(re.findall(r'"(Plot!\w+)"', json.dumps(lay["layout"])))


def test_the_script_carries_the_configs_design(seed_sys):
    src = _script(layout(seed_sys, "x"))

    def const(name):
        return json.loads(re.search(rf"const {name} = (.*?);", src).group(1))

    assert np.array_equal(const("P"), seed_sys.design.P) and np.array_equal(const("GINV"), seed_sys.Ginv)
    assert const("ABSB") == seed_sys.absb and const("THETA_STAR") == seed_sys.theta_star.tolist()


def test_report_writes_the_layout_of_the_logs_config(lockstep_runs, tmp_path):
    from study.system import build_system

    cfg, o = lockstep_runs["seed_2s", "zenoh"]
    out = tmp_path / "layout.json"
    p = dstr_main("report", o.log, "--json", "--foxglove-layout", str(out))
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["foxglove_layout"] == str(out)
    assert out.read_text() == layout_json(build_system(cfg), s["run"]["run_id"])
