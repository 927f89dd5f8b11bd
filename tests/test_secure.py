"""The secure profile: a private CA in one command, mutual TLS between a real learner and real actors on
loopback, hellos that cannot be replayed, revocation of a running actor's certificate, Zenoh configs whose
errors never echo a secret, and the warning for plaintext beyond this machine."""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import time

import pytest
import torch
import zenoh
from cryptography import x509

from bench.learning_budgets import CHECKS
from common import run_folder
from common.addresses import endpoint_port, free_endpoint, plaintext_beyond_loopback
from common.run_folder import atomic_write
from common.wire import identity
from common.wire.identity import NONCE_SECONDS, IdentityError, Nonces, prove
from common.wire.messages import Hello, decode_weights, encode_hello, pack
from common.wire.session import read_zenoh_config, zenoh_config
from tests.service import ProtocolClient, connect_observer, output, safety, usfnav, wait_for

pytestmark = pytest.mark.xdist_group("secure")


def certificate(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def key_lines(*pkis) -> set[str]:
    """The base64 lines of every private key in these PKI folders: none may ever show in a log."""
    return {
        line
        for pki in pkis
        for key in pki.rglob("*key.pem")
        for line in key.read_text().splitlines()
        if not line.startswith("-----")
    }


def run_texts(run) -> str:
    """Everything a run folder holds as text: metrics (rejection reasons among them), summary, config."""
    return " ".join(p.read_text() for p in run.iterdir() if p.suffix in (".json", ".jsonl", ".toml"))


def leaked(logs: str, *pkis) -> list[str]:
    return [line for line in key_lines(*pkis) if line in logs] + (["PRIVATE KEY"] if "PRIVATE KEY" in logs else [])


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
    dotted = usfnav("secure", "add-actor", str(pki), "a2.x")  # a2's certificate proves a2.x: no overlap
    assert dotted.returncode != 0 and "no dots" in dotted.stderr
    nowhere = usfnav("secure", "add-actor", str(tmp_path / "none"), "a3")
    assert nowhere.returncode != 0 and len(nowhere.stderr.strip().splitlines()) == 1


def test_a_secure_learner_admits_only_actors_its_ca_signed_and_new_ones_while_it_runs(tiny_dir, tmp_path, processes):
    pki, rogue = tmp_path / "pki", tmp_path / "rogue"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0,pool").returncode == 0
    assert usfnav("secure", "init", str(rogue), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    port = endpoint_port(free_endpoint())
    tls, tcp = f"tls/127.0.0.1:{port}", f"tcp/127.0.0.1:{port}"
    run = tmp_path / "run"
    fast = ["--set", "history=1", "--set", "status_seconds=1", "--set", "dashboard=false"]
    learner = processes.start(
        "learner", "learner", "--scenes", str(tiny_dir), "--out", str(run), "--secure", str(pki), "--listen", tls,
        *fast,
    )  # fmt: skip
    wait_for(lambda: (run / "learner.json").is_file(), 5, "the learner to listen")
    signed = processes.start("a0", "actor", "--secure", str(pki / "actors" / "a0"), "--connect", tls, "--envs", "4")
    # compose's replicas: two actors share one certificate, each named pool.HOST-PID
    replicas = [
        processes.start(
            f"pool{i}", "actor", "--secure", str(pki / "actors" / "pool"), "--replica", "--connect", tls, "--envs", "2"
        )  # fmt: skip
        for i in range(2)
    ]
    strangers = [
        processes.start("plain", "actor", "--connect", tcp, "--name", "plain", "--envs", "4"),
        processes.start(
            "intruder", "actor", "--secure", str(rogue / "actors" / "a0"), "--connect", tls, "--name", "intruder"
        ),
    ]
    wait_for(lambda: "actor a0 joined" in output(learner), 10, "the CA-signed actor to join")
    # a valid certificate, but for another name: the hello's proof does not match, and the actor says why
    thief = processes.start(
        "thief", "actor", "--secure", str(pki / "actors" / "a0"), "--name", "a1", "--connect", tls, "--envs", "4"
    )
    assert thief.wait(timeout=safety(10)) != 0 and (  # refused at its hello, a few seconds after it starts
        "refused this actor: proof: the certificate names ['a0'], not a1" in output(thief)
    )
    # a client with a valid certificate may still only do what an actor does: its control and weights
    # messages never reach the actors (the ACL), so a0 neither stops nor sees them
    insider = zenoh.open(zenoh_config("client", connect=[tls], base=pki / "actors" / "a0" / "zenoh.json5"))
    try:
        for _ in range(5):
            insider.put("usfnav/run/control", pack("finished", "run", incarnation="", version=1))
            insider.put("usfnav/run/weights", b"\xc1garbage")
        time.sleep(3)
    finally:
        insider.close()
    assert signed.poll() is None and "ignored a" not in output(signed)
    assert usfnav("secure", "add-actor", str(pki), "late").returncode == 0  # while the learner runs
    processes.start("late", "actor", "--secure", str(pki / "actors" / "late"), "--connect", tls, "--envs", "4")
    wait_for(lambda: "actor late joined" in output(learner), 10, "the actor added later to join")
    # every admitted actor has acted before the run ends; the certificate of a0 may ask the learner's status
    watcher = connect_observer(tls, "run", base=pki / "actors" / "a0" / "zenoh.json5")
    try:
        pooled = {f"pool.{socket.gethostname()}-{p.pid}" for p in replicas}
        wait_for(
            lambda: all(watcher.status().actors.get(a, {}).get("frames", 0) > 0 for a in {"a0", "late", *pooled}),
            5,
            "every admitted actor to act",
        )
    finally:
        watcher.close()
    learner.send_signal(signal.SIGINT)
    # refused at the TLS handshake, and each says so in one line rather than "no learner"
    wait_for(lambda: "a secure learner speaks tls/ only" in output(strangers[0]), 5, "the plain actor's reason")
    wait_for(lambda: "the learner refused this actor's certificate" in output(strangers[1]), 5, "the intruder's")
    # SIGINT: a checkpoint and the summary; the actors then hear that the run ended
    assert learner.wait(timeout=safety(3)) == 0 and signed.wait(timeout=safety(3)) == 0  # about 3 s each
    summary = json.loads((run / "summary.json").read_text())
    assert summary["actors"]["a0"]["frames"] > 0 and summary["actors"]["late"]["frames"] > 0
    assert set(summary["actors"]) == {"a0", "late", *pooled}  # neither stranger nor thief ever registered
    assert all(summary["actors"][name]["frames"] > 0 for name in pooled)
    assert signed.returncode == 0 and "ignored a" not in output(signed)  # it never saw the insider's messages
    logs = " ".join(output(p) for p in (learner, signed, thief, *strangers, *replicas)) + run_texts(run)
    assert leaked(logs, pki, rogue) == []


def test_every_refused_sender_leaves_the_secure_learners_parameters_bit_for_bit_unchanged(
    tiny_dir, tmp_path, processes
):
    pki, rogue, run_name = tmp_path / "pki", tmp_path / "rogue", "guarded"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0,a1,a2").returncode == 0
    assert usfnav("secure", "init", str(rogue), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    port = endpoint_port(free_endpoint())
    tls, tcp = f"tls/127.0.0.1:{port}", f"tcp/127.0.0.1:{port}"
    run = tmp_path / "run"
    learner = processes.start(
        "learner", "learner", "--scenes", str(tiny_dir), "--out", str(run), "--secure", str(pki), "--listen", tls,
        "--run", run_name, "--set", "history=1", "--set", "status_seconds=1", "--set", "dashboard=false",
    )  # fmt: skip
    identity = {name: pki / "actors" / name for name in ("a0", "a1", "a2")}
    a0, a1, spy = (ProtocolClient(tls, tiny_dir, run_name, base=identity[n] / "zenoh.json5") for n in identity)
    try:
        before = a0.weights()
        assert any(r.ok is not None for r in a1.hello("a1", identity=identity["a1"]))

        # a plain tcp/ client, and a client whose certificate another CA signed: refused at the handshake
        for config in (zenoh_config("client", connect=[tcp]), zenoh_config("client", connect=[tls],
                       base=rogue / "actors" / "a0" / "zenoh.json5")):  # fmt: skip
            with pytest.raises(zenoh.ZError):
                zenoh.open(config).close()

        # a valid certificate, used for what no actor may do (the access-control list): overhear another actor's
        # updates (and so its token), answer hellos in the learner's place (and so see another's proof), and
        # broadcast weights and control to the actors
        overheard, hijacked, weights, control = [], [], [], []
        spy.session.declare_subscriber(spy.keys.gradients("a0"), overheard.append)
        spy.session.declare_queryable(spy.keys.hello, hijacked.append)
        a0.session.declare_subscriber(a0.keys.weights, lambda sample: weights.append(sample.payload.to_bytes()))
        a0.session.declare_subscriber(a0.keys.control, control.append)
        time.sleep(1)
        for _ in range(3):
            spy.put(spy.keys.weights, b"spoofed weights")
            spy.put(spy.keys.control, pack("finished", run_name, incarnation=before.incarnation, version=1))
        welcomed = a0.hello("a0", identity=identity["a0"])
        assert [r.ok is not None for r in welcomed] == [True]  # the learner's welcome, and no hijacker's reply

        # a valid actor sending under another actor's name: with its own token, with none, and a hello that
        # claims the name with its own certificate
        rejected = sum(a0.status().rejected.values())
        a1.put(a1.keys.gradients("a0"), a1.gradient("a0", token=a1.tokens["a1"]))
        a1.put(a1.keys.gradients("a0"), a1.gradient("a0", token=""))
        proof = prove(identity["a1"], run_name, "a0", a1.nonce("a0"))
        stolen = encode_hello(run_name, Hello("a0", "gradients", 8, "h", 1, proof))
        refused = a1.hello_raw(stolen)
        refused_why = "proof: the certificate names ['a1'], not a0"
        assert [r.err.payload.to_bytes().decode() for r in refused] == [refused_why]
        status = wait_for(
            lambda: (s := a0.status()) and sum(s.rejected.values()) >= rejected + 3 and s, 2, "the rejections"
        )
        reasons = [r["reason"] for r in status.rejections[-3:]]
        assert sum("not the token of actor a0's registration" in r for r in reasons) == 2 and refused_why in reasons
        time.sleep(1)
        assert hijacked == [] and control == []
        # what reached a0 on the weights key is the learner's own broadcast of its unchanged weights
        assert weights and all(decode_weights(w, run_name, a0.spec).incarnation == before.incarnation for w in weights)

        after = a0.weights()
        assert status.updates == 0 and after.version == before.version
        assert all(torch.equal(before.state[k], after.state[k]) for k in before.state)  # bit for bit
        # the same gradient from its registered sender is applied, so the check above could see a change; and
        # the spy never hears it (nor the token it carries)
        a0.put(a0.keys.gradients("a0"), a0.gradient("a0"))
        wait_for(lambda: (s := a0.status()) and s.updates == 1, 1, "the genuine update")
        changed = wait_for(lambda: (w := a0.weights()).version > before.version and w, 1, "the new weights")
        assert not all(torch.equal(before.state[k], changed.state[k]) for k in before.state)
        time.sleep(1)
        assert overheard == []
    finally:
        for client in (a0, a1, spy):
            client.close()
    learner.send_signal(signal.SIGINT)
    assert learner.wait(timeout=safety(3)) == 0  # a checkpoint and the summary
    assert leaked(output(learner) + run_texts(run), pki, rogue) == []


def start_secure_learner(processes, tiny_dir, tmp_path, pki, run_name: str):
    """A secure learner of run `run_name` on a free tls/ port of loopback; its process and endpoint."""
    tls = f"tls/127.0.0.1:{endpoint_port(free_endpoint())}"
    learner = processes.start(
        "learner", "learner", "--scenes", str(tiny_dir), "--out", str(tmp_path / "run"), "--secure", str(pki),
        "--listen", tls, "--run", run_name, "--set", "history=1", "--set", "status_seconds=1",
        "--set", "dashboard=false",
    )  # fmt: skip
    return learner, tls


def test_a_captured_hello_cannot_be_replayed(tiny_dir, tmp_path, processes):
    pki, run_name = tmp_path / "pki", "replay"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    learner, tls = start_secure_learner(processes, tiny_dir, tmp_path, pki, run_name)
    a0 = pki / "actors" / "a0"
    client, other = (ProtocolClient(tls, tiny_dir, run_name, base=a0 / "zenoh.json5") for _ in range(2))
    try:
        captured = encode_hello(
            run_name, Hello("a0", "gradients", 8, "h", 1, prove(a0, run_name, "a0", client.nonce("a0")))
        )
        assert [r.ok is not None for r in client.hello_raw(captured)] == [True]  # the genuine hello
        replayed_why = "proof: the nonce was used already (a replayed hello): ask for a new one"
        for session in (client, other):  # replayed on the same link, and on another
            assert [r.err.payload.to_bytes().decode() for r in session.hello_raw(captured)] == [replayed_why]
        # a nonce the learner never issued, and a proof without one (an actor from before nonces)
        made_up = encode_hello(run_name, Hello("a0", "gradients", 8, "h", 1, prove(a0, run_name, "a0", bytes(40))))
        old = prove(a0, run_name, "a0", b"")
        del old["nonce"]
        for payload, why in (
            (made_up, "proof: a nonce this learner never issued (another learner's, or made up)"),
            (encode_hello(run_name, Hello("a0", "gradients", 8, "h", 1, old)), "proof: no nonce;"),
        ):
            assert [r.err.payload.to_bytes().decode().startswith(why) for r in client.hello_raw(payload)] == [True]
        status = wait_for(lambda: (s := client.status()) and s.rejected.get("hello", 0) >= 4 and s, 1, "the refusals")
        assert status.updates == 0 and set(status.actors) == {"a0"}
        # a fresh nonce still admits the certificate's holder
        assert [r.ok is not None for r in client.hello("a0", identity=a0)] == [True]
    finally:
        client.close()
        other.close()
    learner.send_signal(signal.SIGINT)
    assert learner.wait(timeout=safety(3)) == 0
    refusals = [line for line in output(learner).splitlines() if "nonce was used already" in line]
    assert len(refusals) == 2 and all("rejected a hello message from a0" in line for line in refusals)


def test_nonces_expire_and_are_bound_to_their_learner(monkeypatch):
    nonces, another_learner = Nonces(), Nonces()
    nonce = nonces.issue()
    with pytest.raises(IdentityError, match="never issued"):
        another_learner.check(nonce)
    expires = nonces.check(nonce)
    now = time.monotonic()
    monkeypatch.setattr(identity.time, "monotonic", lambda: now + NONCE_SECONDS + 1)
    with pytest.raises(IdentityError, match=f"older than {NONCE_SECONDS:g} s"):
        nonces.check(nonce)
    nonces.spend(nonce, expires)
    with pytest.raises(IdentityError, match="used already"):
        nonces.spend(nonce, expires)


def test_a_running_actor_whose_certificate_is_revoked_moves_the_parameters_no_more_and_is_refused_at_its_hello(
    tiny_dir, tmp_path, processes
):
    pki, run_name = tmp_path / "pki", "revocation"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0,a1").returncode == 0
    learner, tls = start_secure_learner(processes, tiny_dir, tmp_path, pki, run_name)
    a0, a1 = pki / "actors" / "a0", pki / "actors" / "a1"
    actor = processes.start("a0", "actor", "--secure", str(a0), "--connect", tls, "--envs", "4")
    watcher = ProtocolClient(tls, tiny_dir, run_name, base=a1 / "zenoh.json5")
    try:
        wait_for(lambda: watcher.status().updates > 0, 10, "a0's first applied update")
        revoked = usfnav("secure", "revoke", str(pki), "a0")
        assert revoked.returncode == 0 and "revoked a0's certificate" in revoked.stdout
        assert (pki / "learner" / "revoked.crl.pem").is_file()

        def refused(status, since: float = 0.0) -> int:
            """a0's refusals among the status's latest rejections (a bounded list) logged after `since`."""
            return sum(
                r["sender"] == "a0" and "a0's certificate is revoked" in r["reason"] and r["time"] > since
                for r in status.rejections
            )

        # the running actor carries on with its old token: each of its updates and stats is now refused
        wait_for(lambda: refused(watcher.status()) >= 2, 5, "a0's updates to be refused")
        before, status = watcher.weights(), watcher.status()
        since = max(r["time"] for r in status.rejections)  # counted by time: the list keeps only the latest 50
        wait_for(lambda: refused(watcher.status(), since) >= 3, 6, "more of a0's updates, refused")
        after = watcher.weights()
        assert actor.poll() is None  # it was sending all along
        assert watcher.status().updates == status.updates and after.version == before.version
        assert all(torch.equal(before.state[k], after.state[k]) for k in before.state)  # bit for bit
        logged = [line for line in output(learner).splitlines() if "a0's certificate is revoked" in line]
        assert len(logged) == 1 and "its updates and stats are refused from now on" in logged[0]

        # registering again, as a restarted actor does: refused, and it says why in one line
        actor.send_signal(signal.SIGTERM)
        actor.wait(timeout=safety(3))
        again = processes.start("a0-again", "actor", "--secure", str(a0), "--connect", tls, "--envs", "4")
        assert again.wait(timeout=safety(10)) == 2
        refusal = "proof: the certificate of a0 is revoked (usfnav secure revoke)"
        said = [line for line in output(again).splitlines() if "revoked" in line]
        assert said == [f"usfnav: error: the learner refused this actor: {refusal}"]
        wait_for(lambda: f"rejected a hello message from a0: {refusal}" in output(learner), 1, "the learner's line")
        # another certificate of the same CA is still admitted; revoking again changes nothing
        assert [r.ok is not None for r in watcher.hello("a1", identity=a1)] == [True]
        crl = (pki / "learner" / "revoked.crl.pem").read_bytes()
        twice = usfnav("secure", "revoke", str(pki), "a0")
        assert twice.returncode == 0 and "revoked already" in twice.stdout
        assert (pki / "learner" / "revoked.crl.pem").read_bytes() == crl
    finally:
        watcher.close()
    learner.send_signal(signal.SIGINT)
    assert learner.wait(timeout=safety(3)) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["version"] == after.version


def test_secure_revoke_refuses_bad_input_in_one_line_and_the_learner_a_crl_its_ca_did_not_sign(tiny_dir, tmp_path):
    pki, rogue = tmp_path / "pki", tmp_path / "rogue"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    assert usfnav("secure", "init", str(rogue), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    for args, why in (
        ((str(pki), "nobody"), "holds no actor or relay named nobody"),
        ((str(tmp_path), "a0"), "holds no usfnav CA"),
        ((str(pki), "../a0"), "actor or relay name"),
    ):
        done = usfnav("secure", "revoke", *args)
        said = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(said) == 1 and why in said[0]
    assert not (pki / "learner" / "revoked.crl.pem").exists()
    # a list that another CA signed, put where this learner looks: it refuses to start, in one line
    assert usfnav("secure", "revoke", str(rogue), "a0").returncode == 0
    os.replace(rogue / "learner" / "revoked.crl.pem", pki / "learner" / "revoked.crl.pem")
    learner = usfnav("learner", "--scenes", str(tiny_dir), "--out", str(tmp_path / "run"), "--secure", str(pki),
                     "--listen", f"tls/127.0.0.1:{endpoint_port(free_endpoint())}")  # fmt: skip
    assert learner.returncode == 2 and "a revocation list that this CA did not sign" in learner.stderr
    assert len(learner.stderr.strip().splitlines()) == 1


def test_atomic_write_reaches_the_disk_and_a_failing_writer_leaves_the_old_file(tmp_path, monkeypatch):
    """The revocation list and every checkpoint are written this way."""
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(
        run_folder.os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")) or real_fsync(fd)
    )
    path = tmp_path / "list.pem"
    atomic_write(path, lambda partial: partial.write_text("first"))
    # the partial's bytes before the rename, the folder's entry after it
    assert path.read_text() == "first" and synced == [str(path) + ".partial", str(tmp_path)]

    def failing(partial):
        partial.write_text("half of a")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, failing)
    assert path.read_text() == "first" and sorted(p.name for p in tmp_path.iterdir()) == ["list.pem"]


def test_an_actor_that_the_access_control_keeps_from_the_learner_says_so(tiny_dir, tmp_path, processes):
    pki = tmp_path / "pki"
    assert usfnav("secure", "init", str(pki), "--learner-host", "127.0.0.1", "--actors", "a0").returncode == 0
    config_path = pki / "learner" / "zenoh.json5"
    config = json.loads(config_path.read_text())  # a user's own ACL that forgot the learner's liveliness
    hidden = {"actor-finds-learner-in", "learner-token-out", "actor-watches-learner-in"}
    acl = config["access_control"]
    acl["rules"] = [r for r in acl["rules"] if r["id"] not in hidden]
    acl["policies"][0]["rules"] = [r for r in acl["policies"][0]["rules"] if r not in hidden]
    config_path.write_text(json.dumps(config))
    tls = f"tls/127.0.0.1:{endpoint_port(free_endpoint())}"
    processes.start(
        "learner", "learner", "--scenes", str(tiny_dir), "--out", str(tmp_path / "run"), "--secure", str(pki),
        "--listen", tls, "--set", "history=1", "--set", "dashboard=false",
    )  # fmt: skip
    actor = processes.start("a0", "actor", "--secure", str(pki / "actors" / "a0"), "--connect", tls)
    wait_for(lambda: "the learner's access control hides it from this certificate" in output(actor), 10, "the reason")
    assert actor.poll() is None  # it keeps trying: the learner may come back with another config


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


@pytest.mark.learning
def test_launch_secure_learns_the_tiny_scene_over_mutual_tls_with_a_throwaway_pki(tiny_dir, tmp_path):
    """The distributed learning test of tests/test_distributed.py (gradient mode, 3x the shortest path), over
    TLS; its frame budget is bench/learning_budgets.py's, measured in docs/benchmarks.md."""
    check, run = CHECKS["launch-secure"], tmp_path / "run"
    done = usfnav(*check.command(tiny_dir, run, seed=0), expected=180)  # about 1 to 3 minutes in CI
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "launch: learner on tls/127.0.0.1:" in done.stdout + done.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reached_target"], (summary["frames"], summary["tasks"])
    for task in summary["tasks"]:
        assert task["episodes"] >= 100 and task["mean_length_last_100"] <= check.ratio * task["mean_shortest_last_100"]
    assert set(summary["actors"]) == {"actor-0", "actor-1"} and summary["rejected"] == {}
    pki = run / "pki"
    assert {p.name for p in pki.iterdir()} == {"ca.pem", "ca-key.pem", "learner", "actors"}
    assert sorted(p.name for p in (pki / "actors").iterdir()) == ["actor-0", "actor-1"]
    for folder in (pki / "learner", pki / "actors" / "actor-0", pki / "actors" / "actor-1"):
        assert {p.name for p in folder.iterdir()} == {"ca.pem", "cert.pem", "key.pem", "zenoh.json5"}
        assert stat.S_IMODE((folder / "key.pem").stat().st_mode) == 0o600
    assert leaked(done.stdout + done.stderr + run_texts(run), pki) == []
