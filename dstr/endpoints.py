"""Per-run transport plans: which endpoints each process uses.

By default nothing listens beyond the host: Zenoh peers listen on per-run
unix sockets (or free 127.0.0.1 ports) with multicast and gossip scouting
off, keys scoped by the run id; CAN over udp_multicast uses an
interface-local ff11:: group with hop limit 0 on a port of its own.

Zenoh topology: with gossip off a peer only hears the peers it is linked to,
so every process listens on its own endpoint and the launcher starts them
in the order recorder, controller, plant, each dialling the ones already up
(the controller dials the recorder; the plant dials both). A config that sets ``listen``/``connect``
(a zenohd router, or remote hosts) is used as written for every process.
"""

from __future__ import annotations

import json
from pathlib import Path

from bus.ports import free_tcp_port, free_udp_port
from bus.settings import InprocSettings, settings_from_dict, settings_to_dict
from dstr.config import Config, can_settings, zenoh_settings

__all__ = ["ROLES", "plan_endpoints", "dump_plan", "load_plan"]

ROLES = ("plant", "controller", "record")


def plan_endpoints(cfg: Config, run_dir: Path, record: bool = True) -> dict:
    """Transport settings per role for one run.

    Parameters
    ----------
    cfg : Config
        Effective config.
    run_dir : Path
        A per-run directory (holds the unix sockets); keep its path short
        (unix socket paths are limited to 107 bytes).
    """
    kind = cfg.transport.kind
    if kind == "inproc":
        s = InprocSettings(hub_name="dstr")
        return {r: s for r in ROLES}
    if kind == "can":
        c = cfg.transport.can
        s = can_settings(c, port=c.port if c.port else free_udp_port())
        return {r: s for r in ROLES}
    z = cfg.transport.zenoh
    if z.listen or z.connect:
        s = zenoh_settings(z)
        return {r: s for r in ROLES}
    if z.endpoint == "unixsock":
        ep_p, ep_c, ep_r = (f"unixsock-stream/{run_dir / n}" for n in ("p.sock", "c.sock", "r.sock"))
    else:
        ep_p, ep_c, ep_r = (f"tcp/127.0.0.1:{free_tcp_port()}" for _ in range(3))
    # Start order is recorder, controller, plant, and each dials only endpoints that
    # already listen, so every link is up when the plant sends its first frame.
    rec = (ep_r,) if record else ()
    return {
        "record": zenoh_settings(z, listen=(ep_r,), connect=()),
        "controller": zenoh_settings(z, listen=(ep_c,), connect=rec),
        "plant": zenoh_settings(z, listen=(ep_p,), connect=(ep_c,) + rec),
    }


def dump_plan(plan: dict) -> str:
    """JSON text of a plan (for a child's ``--endpoints``)."""
    return json.dumps({r: settings_to_dict(s) for r, s in plan.items()})


def load_plan(text: str) -> dict:
    """Inverse of :func:`dump_plan`."""
    return {r: settings_from_dict(d) for r, d in json.loads(text).items()}
