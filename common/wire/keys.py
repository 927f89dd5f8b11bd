"""The key-expression layout, namespaced by run so that several runs can share one Zenoh router.

usfnav/<run>/learner/hello        queryable  an actor registers; the reply is its welcome
usfnav/<run>/learner/weights      queryable  the latest weights, so a new actor starts at once
usfnav/<run>/learner/status       queryable  counters, lag and fleet, as a msgpack map
usfnav/<run>/weights              pub/sub    versioned weights, every weights_seconds
usfnav/<run>/control              pub/sub    the learner announces the end of the run
usfnav/<run>/gradients/<actor>    pub/sub    gradient mode updates
usfnav/<run>/rollouts/<actor>     pub/sub    rollout mode updates
usfnav/<run>/stats/<actor>        pub/sub    finished episodes, frames/s, weight latency
usfnav/<run>/alive/learner        liveliness the learner is up
usfnav/<run>/alive/actors/<actor> liveliness an actor is up
"""

from __future__ import annotations

import re

ROOT = "usfnav"
NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_name(kind: str, name: str) -> str:
    if not NAME.match(name):
        raise ValueError(f"{kind} name {name!r}: use 1 to 64 letters, digits, '.', '_' or '-'")
    return name


class Keys:
    def __init__(self, run: str):
        self._lay_out(check_name("run", run))

    @classmethod
    def every_run(cls) -> Keys:
        """The same layout with `*` for the run: key expressions that match those keys of every run (the
        secure profile's access control, deploy/pki.py)."""
        keys = cls.__new__(cls)
        keys._lay_out("*")
        return keys

    def _lay_out(self, run: str) -> None:
        self.run = run
        prefix = f"{ROOT}/{run}"
        self.hello = f"{prefix}/learner/hello"
        self.weights_query = f"{prefix}/learner/weights"
        self.status = f"{prefix}/learner/status"
        self.weights = f"{prefix}/weights"
        self.control = f"{prefix}/control"
        self.learner_alive = f"{prefix}/alive/learner"
        self.actors_alive = f"{prefix}/alive/actors/*"
        self.gradients_all = f"{prefix}/gradients/*"
        self.rollouts_all = f"{prefix}/rollouts/*"
        self.stats_all = f"{prefix}/stats/*"
        self._prefix = prefix

    def gradients(self, actor: str) -> str:
        return f"{self._prefix}/gradients/{actor}"

    def rollouts(self, actor: str) -> str:
        return f"{self._prefix}/rollouts/{actor}"

    def stats(self, actor: str) -> str:
        return f"{self._prefix}/stats/{actor}"

    def actor_alive(self, actor: str) -> str:
        return f"{self._prefix}/alive/actors/{actor}"

    @staticmethod
    def last_chunk(key: str) -> str:
        return str(key).rsplit("/", 1)[-1]

    @staticmethod
    def runs_from_learner_tokens(keys: list[str]) -> list[str]:
        """Run names from `usfnav/<run>/alive/learner` liveliness keys."""
        return sorted(
            {str(k).split("/")[1] for k in keys if str(k).startswith(f"{ROOT}/") and str(k).endswith("/alive/learner")}
        )

    @staticmethod
    def any_learner() -> str:
        return f"{ROOT}/*/alive/learner"
