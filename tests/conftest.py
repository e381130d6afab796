"""Shared fixtures: the seed config and its system."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from dstr.config import load_config
from dstr.system import build_system

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def seed_cfg():
    return load_config(ROOT / "configs" / "default.toml")


@pytest.fixture(scope="session")
def seed_sys(seed_cfg):
    return build_system(seed_cfg)


def replace_sim(cfg, **kw):
    """A copy of ``cfg`` with [simulation] fields replaced."""
    return dataclasses.replace(cfg, simulation=dataclasses.replace(cfg.simulation, **kw))
