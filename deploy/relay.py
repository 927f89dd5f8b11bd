"""`usfnav relay`: a Zenoh router on an actor host, between that host's actors and the learner.

Without it every actor process holds its own link to the learner, so the learner sends each weights broadcast
once per actor process. A relay is a Zenoh session in router mode that connects to the learner (itself a
router) and listens for the actors of its host. Zenoh routes between the two routers by itself: the learner
sends each broadcast once to each relay, which delivers it to its actors, and the actors' updates, hellos,
weights queries, stats and liveliness tokens reach the learner through it. The relay adds no protocol of its
own and knows nothing of runs, so any number of runs go through one relay.
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import threading
from pathlib import Path

import zenoh

from common.addresses import RELAY_ENDPOINT, check_endpoint, plaintext_beyond_loopback
from common.wire.session import read_zenoh_config, zenoh_config

LOG = logging.getLogger("usfnav.relay")
POLL_SECONDS = 1.0  # how often the link to the learner is looked at, for its up and down log lines
QUIET_POLLS = 10  # polls without a link before the relay says it still has none


@dataclasses.dataclass(frozen=True)
class RelaySpec:
    connect: tuple[str, ...]  # the learner's Zenoh endpoints
    listen: tuple[str, ...] = (RELAY_ENDPOINT,)  # where this host's actors connect
    zenoh_config: str | None = None  # a Zenoh json5 file to start from (deploy/zenoh/, or a relay's identity)
    secure: bool = False  # zenoh_config is the identity folder's of usfnav secure add-relay

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(check_endpoint(e) for e in self.connect))
        object.__setattr__(self, "listen", tuple(check_endpoint(e) for e in self.listen))
        if not self.connect:
            raise ValueError("a relay needs the learner's endpoint (--connect)")
        if not self.listen:
            raise ValueError("a relay needs an endpoint for its actors (--listen)")
        if self.secure and self.zenoh_config:
            check_relay_identity(self.zenoh_config)


def check_relay_identity(config_path: str) -> None:
    """A relay both listens (for its actors) and connects (to the learner) over TLS, so its identity folder
    names a certificate for both; an actor's folder or the learner's names only one of them."""
    config = read_zenoh_config(config_path)
    for key in ("listen_certificate", "connect_certificate"):
        if config.get_json(f"transport/link/tls/{key}") in ("null", '""'):
            raise ValueError(
                f"--secure: {Path(config_path).parent} is not a relay's identity (an actor's or the learner's?); "
                "make one with usfnav secure add-relay DIR NAME"
            )


def relay_config(spec: RelaySpec) -> zenoh.Config:
    # shared memory on for this host's actors, whatever the file says: Zenoh uses it only on links where both
    # ends enable it on one machine, so the link to a learner on another host stays TCP (or TLS)
    return zenoh_config("router", listen=spec.listen, connect=spec.connect, base=spec.zenoh_config, shared_memory=True)


def learner_links(session: zenoh.Session) -> dict[str, str]:
    """The routers this relay holds a link to (the learner's), by ZID, each with the address it reached."""
    routers = {str(t.zid) for t in session.info.transports() if t.whatami == zenoh.WhatAmI.ROUTER}
    return {str(link.zid): str(link.dst) for link in session.info.links() if str(link.zid) in routers}


def route(session: zenoh.Session, spec: RelaySpec, stop: threading.Event) -> None:
    """Watch the link to the learner until `stop`: Zenoh does the routing itself."""
    LOG.info(
        f"relay: listening on {', '.join(spec.listen)} for this host's actors; linking to the learner at "
        f"{', '.join(spec.connect)}"
    )
    linked: dict[str, str] = {}
    unlinked_polls = 0  # since the start, or since the link went down
    while True:
        now = learner_links(session)
        for zid in now.keys() - linked.keys():
            LOG.info(f"relay: linked to the learner at {now[zid]} (router {zid})")
        for zid in linked.keys() - now.keys():
            LOG.info(f"relay: lost the link to the learner at {linked[zid]} (router {zid}); reconnecting")
        linked, unlinked_polls = now, 0 if now else unlinked_polls + 1
        if unlinked_polls == QUIET_POLLS:  # once per outage: the actors behind it say what they wait for
            LOG.info(f"relay: no learner at {', '.join(spec.connect)} yet; retrying")
        if stop.wait(POLL_SECONDS):
            break
    LOG.info("relay: stopping")


def run_relay(spec: RelaySpec, stop: threading.Event | None = None) -> int:
    """Route between this host's actors and the learner until SIGTERM or Ctrl-C (or `stop`), then close the
    router; returns 0. Logs a line when it listens, and whenever its link to the learner comes up or goes down
    (it reconnects by itself, as often as the learner comes back)."""
    stop = stop or threading.Event()
    for endpoint in plaintext_beyond_loopback(spec.listen):
        LOG.warning(
            f"relay: {endpoint} is plaintext beyond this machine: anyone who can reach the port can act as an actor "
            "of every run behind it (use --secure; deploy/README.md)"
        )
    # the signals only stop the loop, so that the router is closed; set before it opens, restored after
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {n: signal.signal(n, lambda signum, frame: stop.set()) for n in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            session = zenoh.open(relay_config(spec))
        except zenoh.ZError:
            # Zenoh's own text is not shown: for a TLS config it can quote the file (common/wire/session.py)
            raise ValueError(
                f"the relay could not open its router on {', '.join(spec.listen)}: is the port taken, the address "
                "not this host's, or a certificate in its config unreadable?"
            ) from None
        try:
            route(session, spec, stop)
        finally:
            session.close()
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    return 0
