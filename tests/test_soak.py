"""A short fault-injection soak (bench/soak.py) for CI: three actors killed with SIGKILL and restarted, the
learner killed and resumed, the run folder's disk filled during checkpoints, and a 10 s link cut between two
network namespaces. Each asserts what a user would notice: killed actors rejoin, a resumed learner carries on
with the same actors and never repeats a version, a full disk neither stops training nor spoils the last
checkpoint, the actors come back after a cut, and no process is left behind. docs/reliability.md has the
figures of the full soak."""

from __future__ import annotations

import pytest

from bench.soak import soak

# each wait of the soak may take 5 times its time on the development machine, and the whole soak has a
# deadline many times what its phases take: both are safety nets (a test asserts behaviour, bench/soak.py
# prints the times: docs/reliability.md)
PATIENCE = 5

pytestmark = pytest.mark.xdist_group("soak")  # one after the other on one test process: the timings mean more


def failures(report, prefix: str) -> str:
    return report.explain(prefix) + "\n\n" + report.table()


@pytest.fixture(scope="module")
def loopback(tiny_dir, tmp_path_factory):
    """One loopback run, 2 actors: 3 actor kills, then the learner's kill and --resume."""
    folder = tmp_path_factory.mktemp("soak-loopback")
    return soak(
        tiny_dir,
        folder,
        {"kills", "learner"},
        minutes=20,  # a safety deadline: the phases take about 70 s on the development machine
        kills=3,
        kill_gap=(0.5, 1.5),
        patience=PATIENCE,
    )


def test_killed_actors_rejoin_and_no_process_is_left_behind(loopback):
    assert loopback.passed("kills:"), failures(loopback, "kills:")
    assert loopback.values["kills survived"] == 3
    assert len(loopback.values["rejoin time min / median / max"]) == 3  # each killed actor rejoined
    for check in ("loopback: learner ends cleanly", "loopback: final checkpoint loads", "loopback: actors exit"):
        assert loopback.passed(check), failures(loopback, check)
    assert loopback.passed("loopback: no process outlives the run"), failures(loopback, "loopback:")
    assert loopback.passed("no process left behind"), failures(loopback, "no process")


def test_killed_learner_resumes_and_the_same_actors_train_it(loopback):
    for check in (
        "learner: checkpoint valid after the kill",
        "learner: actors train the resumed learner",
        "learner: actors were never restarted",
        "learner: the kill loses only the updates since the last checkpoint",
    ):
        assert loopback.passed(check), failures(loopback, check)


def test_resumed_learner_never_repeats_a_version(loopback):
    """The resumed learner's first version is above every version the killed one published."""
    assert loopback.passed("learner: versions monotonic"), failures(loopback, "learner: versions")


def test_a_full_disk_during_checkpoints_neither_stops_training_nor_spoils_the_last_checkpoint(tiny_dir, tmp_path):
    # minutes: a safety deadline; the phase takes about 40 s on the development machine
    report = soak(tiny_dir, tmp_path, {"disk"}, minutes=15, checkpoint_seconds=1, patience=PATIENCE)  # about 40 s
    mount = report.find("disk: tmpfs mount")
    if mount is not None and not mount.ok:
        pytest.skip(f"cannot mount a tmpfs here: {mount.detail}")
    assert report.passed("no process left behind"), failures(report, "no process")
    for check in (
        "disk: training goes on while the disk is full",
        "disk: the previous checkpoint stays valid",
        "disk: the error is logged once per checkpoint interval",
        "disk: the next checkpoint succeeds once space is free",
        "disk: final checkpoint loads",
    ):
        assert report.passed(check), failures(report, "disk:")


def test_actors_train_again_after_a_10_s_link_cut(tiny_dir, tmp_path):
    # minutes: a safety deadline; the phase takes about 40 s on the development machine
    report = soak(tiny_dir, tmp_path, {"link"}, minutes=15, cut_seconds=10, patience=PATIENCE)  # about 40 s
    namespaces = report.find("link: network namespaces")
    if namespaces is not None and not namespaces.ok:
        pytest.skip(f"ip netns is not available here: {namespaces.detail}")
    assert report.passed("no process left behind"), failures(report, "no process")
    assert report.passed("link: actors train again after the cut"), failures(report, "link:")
    assert report.passed("link: learner and actors survive the cut"), failures(report, "link:")
    assert report.passed("link: final checkpoint loads"), failures(report, "link:")
