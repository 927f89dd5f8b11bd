"""Zenoh sessions for the learner and relays (router mode) and actors (client mode).

The settings that matter, and why (see docs/protocol.md):
- no multicast scouting: endpoints are explicit, and test traffic stays on loopback;
- a larger shared-memory pool, so same-host weights and gradients (tens of MB) go through /dev/shm;
- a fast reconnect, so actors resume within about a second of a learner restart.
A user's own Zenoh config file (json5) is read first, and these are applied on top of it.
"""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

SHM_POOL_BYTES = 256 * 1024 * 1024


# file paths a TLS config names: resolved against the config file's folder, so that a folder of a key, its
# certificate and their config (`usfnav secure init`) works wherever it is copied
TLS_FILES = (
    "root_ca_certificate",
    "listen_private_key",
    "listen_certificate",
    "connect_private_key",
    "connect_certificate",
)


def read_zenoh_config(path: str | Path) -> zenoh.Config:
    """A user's Zenoh json5 file. Zenoh's own error text for an invalid file can quote the whole config,
    passwords included (`Config.from_file`), so it is never shown: the error says where to look instead."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"zenoh config {path} does not exist")
    try:
        config = zenoh.Config.from_json5(path.read_text())
    except (zenoh.ZError, UnicodeDecodeError):
        raise ValueError(
            f"zenoh config {path} is not a valid Zenoh config (Zenoh's message is not shown, as it can quote "
            "secrets from the file; check the file against deploy/zenoh/ and the Zenoh manual)"
        ) from None
    for key in TLS_FILES:
        named = config.get_json(f"transport/link/tls/{key}")
        if named not in ("null", '""'):
            file = Path(json.loads(named))
            config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(path.parent / file)))
    return config


def zenoh_config(
    mode: str,
    listen: list[str] = (),
    connect: list[str] = (),
    base: str | Path | None = None,
    shared_memory: bool = False,
) -> zenoh.Config:
    """`shared_memory`: on, with the large pool, even where `base` turns it off. A relay wants it for its own
    host's actors while the file it shares with the learner turns it off; Zenoh probes each link and uses it
    only where both ends enable it on one host, so the link to another host stays plain."""
    zenoh.try_init_log_from_env()  # RUST_LOG=zenoh=debug shows why Zenoh closed a link or dropped a message
    if base:
        config = read_zenoh_config(base)
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    if shared_memory:
        config.insert_json5("transport/shared_memory/enabled", "true")
    if shared_memory or not base:
        config.insert_json5("transport/shared_memory/transport_optimization/pool_size", str(SHM_POOL_BYTES))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        config.insert_json5("connect/timeout_ms", "2000")
        config.insert_json5(
            "connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2})
        )
    return config
