"""The secure profile's first part: a private CA in one command, mutual TLS between a real learner and real
actors on loopback, Zenoh configs whose errors never echo a secret, and the warning for plaintext beyond
this machine."""

from __future__ import annotations

import json
import stat
import time

import pytest
import zenoh
from cryptography import x509

from common.addresses import free_endpoint, plaintext_beyond_loopback
from common.wire.messages import pack
from common.wire.session import read_zenoh_config, zenoh_config
from tests.service import output, usfnav, wait_for

pytestmark = pytest.mark.xdist_group("secure")


def certificate(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_secure_init_writes_a_ca_and_one_folder_per_machine_with_private_keys_0600(tmp_path):
    pki = tmp_path / "pki"
    done = usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1,learner.example", "--actors", "a0,a1")
    assert done.returncode == 0, done.stderr
    assert "PRIVATE KEY" not in done.stdout + done.stderr
    for folder in (pki / "learner", pki / "actors" / "a0", pki / "actors" / "a1"):
        assert sorted(p.name for p in folder.iterdir()) == ["ca.pem", "cert.pem", "key.pem", "zenoh.json5"]
        assert stat.S_IMODE((folder / "key.pem").stat().st_mode) == 0o600
        assert "BEGIN PRIVATE KEY" in (folder / "key.pem").read_text()
        read_zenoh_config(folder / "zenoh.json5")  # Zenoh accepts it, paths resolved in the folder
    assert stat.S_IMODE((pki / "ca-key.pem").stat().st_mode) == 0o600
    assert not any(p.name == "ca-key.pem" for p in (pki / "actors").rglob("*"))  # an actor's folder holds no CA key
    ca = certificate(pki / "ca.pem")
    learner = certificate(pki / "learner" / "cert.pem")
    learner.verify_directly_issued_by(ca)
    names = learner.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert names.get_values_for_type(x509.DNSName) == ["learner.example"]
    actor = certificate(pki / "actors" / "a0" / "cert.pem")
    actor.verify_directly_issued_by(ca)
    assert actor.subject.rfc4514_string() == "CN=a0"  # the name Zenoh's access control knows it by

    added = usfnav("secure", "add-actor", str(pki), "a2")
    assert added.returncode == 0 and (pki / "actors" / "a2" / "key.pem").is_file()
    again = usfnav("secure", "add-actor", str(pki), "a2")
    assert again.returncode != 0 and "exists already" in again.stderr
    twice = usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1")
    assert twice.returncode != 0 and "already holds a CA" in twice.stderr
    nowhere = usfnav("secure", "add-actor", str(tmp_path / "none"), "a3")
    assert nowhere.returncode != 0 and len(nowhere.stderr.strip().splitlines()) == 1


def test_a_secure_learner_admits_only_actors_its_ca_signed_and_new_ones_while_it_runs(tiny_dir, tmp_path, processes):
    pki, rogue = tmp_path / "pki", tmp_path / "rogue"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    assert usfnav("secure", "init", str(rogue), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    port = free_endpoint().rsplit(":", 1)[1]
    tls, tcp = f"tls/127.0.0.1:{port}", f"tcp/127.0.0.1:{port}"
    run = tmp_path / "run"
    fast = ["--set", "history=1", "--set", "status_seconds=1", "--set", "dashboard=false"]
    learner = processes.start(
        "learner", "learner", "--scenes", str(tiny_dir), "--out", str(run), "--secure", str(pki), "--listen", tls,
        "--minutes", "1.0", *fast,
    )  # fmt: skip
    wait_for(lambda: (run / "learner.json").is_file(), 60, "the learner to listen")
    signed = processes.start("a0", "actor", "--secure", str(pki / "actors" / "a0"), "--connect", tls, "--envs", "4")
    strangers = [
        processes.start("plain", "actor", "--connect", tcp, "--name", "plain", "--envs", "4"),
        processes.start(
            "intruder", "actor", "--secure", str(rogue / "actors" / "a0"), "--connect", tls, "--name", "intruder"
        ),
    ]
    wait_for(lambda: "actor a0 joined" in output(learner), 90, "the CA-signed actor to join")
    # a valid certificate, but for another name: the hello's proof does not match, and the actor says why
    thief = processes.start(
        "thief", "actor", "--secure", str(pki / "actors" / "a0"), "--name", "a1", "--connect", tls, "--envs", "4"
    )
    assert thief.wait(timeout=90) != 0 and "refused this actor: proof: the certificate names ['a0'], not a1" in (
        output(thief)
    )
    # a client with a valid certificate may still only do what an actor does: its control and weights
    # messages never reach the actors (the ACL), so a0 neither stops nor sees them
    insider = zenoh.open(zenoh_config("client", connect=[tls], base=pki / "actors" / "a0" / "zenoh.json5"))
    try:
        for _ in range(5):
            insider.put("usfnav/run/control", pack("finished", "run", version=1))
            insider.put("usfnav/run/weights", b"\xc1garbage")
        time.sleep(3)
    finally:
        insider.close()
    assert signed.poll() is None and "ignored a" not in output(signed)
    assert usfnav("secure", "add-actor", str(pki), "late").returncode == 0  # while the learner runs
    processes.start("late", "actor", "--secure", str(pki / "actors" / "late"), "--connect", tls, "--envs", "4")
    wait_for(lambda: "actor late joined" in output(learner), 90, "the actor added later to join")
    time.sleep(3)
    assert all("no learner at" in output(p) for p in strangers)  # refused at the TLS handshake
    assert learner.wait(timeout=120) == 0 and signed.wait(timeout=30) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["actors"]["a0"]["frames"] > 0 and summary["actors"]["late"]["frames"] > 0
    assert set(summary["actors"]) == {"a0", "late"}  # neither stranger nor thief ever registered
    logs = " ".join(output(p) for p in (learner, signed, thief, *strangers))
    assert "PRIVATE KEY" not in logs


def test_secure_refuses_plain_endpoints_and_mixed_configs(tiny_dir, tmp_path):
    pki = tmp_path / "pki"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1").returncode == 0
    plain = usfnav("learner", "--scenes", str(tiny_dir), "--out", str(tmp_path / "r"), "--secure", str(pki),
                   "--listen", "tcp/127.0.0.1:7447")  # fmt: skip
    assert plain.returncode != 0 and "TLS only" in plain.stderr
    mixed = usfnav("actor", "--secure", str(pki), "--zenoh-config", "x.json5", "--connect", "tls/127.0.0.1:1")
    assert mixed.returncode != 0 and "leave out --zenoh-config" in mixed.stderr


def test_a_bad_zenoh_config_is_refused_without_echoing_its_secrets(tmp_path):
    secret = "s3cret-that-must-not-show"
    bad = tmp_path / "bad.json5"
    bad.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"password": secret}}}, "nonsense": {"x": secret}}))
    with pytest.raises(ValueError) as refused:
        zenoh_config("client", connect=["tcp/127.0.0.1:1"], base=bad)
    assert secret not in str(refused.value) and "not a valid Zenoh config" in str(refused.value)


def test_plaintext_endpoints_beyond_loopback_are_the_ones_warned_about():
    assert plaintext_beyond_loopback(["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/10.0.0.1:7447"]) == []
    assert plaintext_beyond_loopback(["tcp/0.0.0.0:7447", "tcp/10.0.0.5:7447"]) == [
        "tcp/0.0.0.0:7447",
        "tcp/10.0.0.5:7447",
    ]


def test_launch_secure_trains_over_mutual_tls_with_a_throwaway_pki(tiny_dir, tmp_path):
    run = tmp_path / "run"
    done = usfnav(
        "launch", "--scenes", str(tiny_dir), "--out", str(run), "--secure", "--actors", "2", "--envs", "8",
        "--minutes", "0.4", "--set", "history=1", "--set", "dashboard=false", timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "launch: learner on tls/127.0.0.1:" in done.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["updates"] > 0 and all(a["frames"] > 0 for a in summary["actors"].values())
    pki = run / "pki"
    assert sorted(p.name for p in (pki / "actors").iterdir()) == ["actor-0", "actor-1"]
    assert {p.name for p in (pki / "learner").iterdir()} == {"ca.pem", "cert.pem", "key.pem", "zenoh.json5"}
    assert "PRIVATE KEY" not in done.stdout + done.stderr
