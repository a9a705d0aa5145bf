"""`uavbridge router --zenoh-config FILE`: a Zenoh router for a swarm whose agents run as
clients (TLS/mTLS, access control), because pip's eclipse-zenoh ships no ``zenohd``.

The file is Zenoh's own JSON5 configuration (``deploy/zenoh/router.json5`` is the example:
TLS listen endpoint, mTLS required, per-certificate ACL). Its ``mode`` must be ``router``
(or absent). Runs until SIGINT/SIGTERM; logs every link that opens or closes with the
certificate common name the router authenticated (Zenoh's ``auth_identifier``). Access
control is enforced by this process on what it routes: see ``deploy/zenoh/README.md``
for what Zenoh 1.10 does and does not filter.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading

import zenoh

from uavbridge.errors import UserError
from uavbridge.runtime.bus import BusConfig, BusError, zenoh_config, zenoh_error_line

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-config", metavar="FILE", required=True,
                   help="Zenoh JSON5 router configuration (listen endpoints, TLS/mTLS, access_control)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="replace the file's listen endpoints (repeatable), e.g. tls/0.0.0.0:7447")
    p.add_argument("--zenoh-log", default=None, metavar="LEVEL",
                   help="Zenoh's own log level on stderr (error, warn, info, debug; default: off, or RUST_LOG)")


def load_router_config(path: str, listen: list[str] | None = None) -> zenoh.Config:
    """The router's zenoh.Config; UserError (one line) when unusable."""
    try:
        conf = zenoh_config(BusConfig(zenoh_config_file=path))
    except BusError as exc:
        raise UserError(str(exc)) from None
    mode = json.loads(conf.get_json("mode") or "null")
    if mode not in (None, "router"):
        raise UserError(f"--zenoh-config {path}: mode is {mode!r}; a router needs mode: 'router'")
    try:
        conf.insert_json5("mode", '"router"')
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
    except Exception as exc:  # ZError: a bad endpoint
        raise UserError(f"--listen: {zenoh_error_line(exc)}") from None
    return conf


def _describe(link) -> str:
    cn = link.auth_identifier
    return f"{link.dst} -> {link.src}" + (f" (certificate {cn})" if cn else " (no certificate)")


def run(args: argparse.Namespace) -> int:
    if args.zenoh_log:
        zenoh.init_log_from_env_or(args.zenoh_log)
    else:
        zenoh.try_init_log_from_env()
    conf = load_router_config(args.zenoh_config, args.listen)
    endpoints = json.loads(conf.get_json("listen/endpoints") or "[]")
    acl = json.loads(conf.get_json("access_control/enabled") or "false")
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(conf)
        except Exception as exc:
            raise UserError(f"cannot start the router: {zenoh_error_line(exc)}") from None
        try:
            def on_link(ev) -> None:
                try:
                    if ev.kind == zenoh.SampleKind.PUT:
                        log.info("connected: %s", _describe(ev.link))
                    else:
                        log.info("disconnected: %s", _describe(ev.link))
                except Exception:  # never raise into Zenoh's thread
                    log.exception("link event")

            # history: links accepted while open() was still returning are reported too
            listener = session.info.declare_link_events_listener(on_link, history=True)
            log.info("router %s listening on %s (access control %s); Ctrl-C to stop", session.zid(),
                     ", ".join(endpoints) or "nothing", "on" if acl else "OFF")
            while not stop.wait(0.5):
                pass
            log.info("stopping")
            listener.undeclare()
        finally:
            session.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    return 0
