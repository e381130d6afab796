"""Process entry points started by `dstr run`: `dstr plant`, `dstr controller`, `dstr record`.

Each is a thin shell: configure (config, transport, service) -> run -> close,
then it writes its result (``--out``, an ``.npz``) and exits 0 (complete),
1 (peer lost, aborted) or 130 (interrupted by SIGINT/SIGTERM).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from pathlib import Path

import numpy as np

from bus.codec import run_tag_for
from bus.transport import Channel, open_transport
from dstr.cli import EXIT_FAIL, EXIT_INTERRUPTED, EXIT_OK
from dstr.config import load_config
from dstr.endpoints import load_plan
from dstr.system import build_system, design_from_config

__all__ = ["cmd_process", "save_result", "save_result_dict", "load_result", "exit_code_for"]


def exit_code_for(status: str) -> int:
    """Process exit status for a service status."""
    if status == "complete":
        return EXIT_OK
    if status == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_FAIL


def save_result(path: str | Path, result) -> None:
    """Write a service result dataclass as ``.npz`` (arrays) plus a JSON ``meta`` entry."""
    arrays, meta = {}, {}
    for f in dataclasses.fields(result):
        v = getattr(result, f.name)
        if isinstance(v, np.ndarray):
            arrays[f.name] = v
        else:
            meta[f.name] = v
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)  # atomic: a reader never sees half a result


def save_result_dict(path: str | Path, meta: dict) -> None:
    """Write a plain dict result (no arrays) in the same format."""
    tmp = Path(str(path) + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)))
    tmp.replace(path)


def load_result(path: str | Path) -> dict:
    """Read what :func:`save_result` wrote: a dict of arrays plus the meta fields."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files if k != "meta"}
        out.update(json.loads(str(z["meta"])))
    return out


def _install_stop(service) -> None:
    def handler(signum, frame):
        service.request_stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def make_plant_service(cfg, transport, run_id):
    from plant_sim.service import PlantService

    sys_ = build_system(cfg)
    return PlantService(sys_.exact_plant(), transport, run_tag_for(run_id), sys_.N,
                        peer_timeout_s=cfg.run.peer_timeout_s, startup_timeout_s=cfg.run.startup_timeout_s,
                        retransmit_s=cfg.run.retransmit_s, loss_action=cfg.run.loss_action)


def make_controller_service(cfg, transport, run_id):
    from controller.kernel import DirectSTR
    from controller.service import ControllerService
    from dstr.config import command_from_config
    from dstr.system import n_samples

    # The controller is built from the design alone: reference model, Q, Gamma, sgn(b).
    a = cfg.adaptation
    kernel = DirectSTR(design_from_config(cfg), cfg.simulation.h, a.theta0, a.xm0)
    return ControllerService(kernel, command_from_config(cfg.command), transport, run_tag_for(run_id),
                             n_samples(cfg.simulation.duration, cfg.simulation.h),
                             peer_timeout_s=cfg.run.peer_timeout_s, startup_timeout_s=cfg.run.startup_timeout_s)


SUBSCRIPTIONS = {
    "plant": frozenset({Channel.ACT}),
    "controller": frozenset({Channel.MEAS, Channel.END}),
    "record": frozenset({Channel.MEAS, Channel.ACT, Channel.TELE, Channel.END}),
}


def cmd_process(args: argparse.Namespace) -> int:
    role = args.command
    cfg = load_config(args.config)
    plan = load_plan(args.endpoints) if args.endpoints else None
    if plan is None:
        raise SystemExit(f"dstr {role}: --endpoints is required (the launcher provides it)")
    if role == "record":
        from dstr.recorder import run_recorder

        return run_recorder(cfg, plan["record"], args.run_id, args.log, args.out)
    with open_transport(plan[role], args.run_id, SUBSCRIPTIONS[role]) as tr:
        make = make_plant_service if role == "plant" else make_controller_service
        service = make(cfg, tr, args.run_id)
        _install_stop(service)
        result = service.run()
    if args.out:
        save_result(args.out, result)
    if result.message:
        print(f"dstr {role}: {result.message}", file=sys.stderr)
    return exit_code_for(result.status)
