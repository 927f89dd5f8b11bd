"""Zenoh sessions for the learner (router mode) and actors (client mode).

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


def zenoh_config(
    mode: str, listen: list[str] = (), connect: list[str] = (), base: str | Path | None = None
) -> zenoh.Config:
    if base:
        if not Path(base).is_file():
            raise ValueError(f"zenoh config {base} does not exist")
        try:
            config = zenoh.Config.from_file(str(base))
        except zenoh.ZError as exc:
            raise ValueError(f"zenoh config {base}: {exc}") from None
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    if not base:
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
