"""The container and cluster files of the secure profile (Dockerfile, deploy/compose.yaml, deploy/k8s/), checked
offline: no Docker engine and no cluster. The schema validators catch wrong fields and types; what only a real
API server or compose would notice (selectors against labels, names that refer to other objects, the Zenoh
configs inside the ConfigMap, the actors' init script) is checked here by hand."""

from __future__ import annotations

import copy
import fnmatch
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import kubernetes_validate
import pytest
import yaml
import zenoh

from common.wire.identity import REVOCATION_LIST, certificate_name
from common.wire.session import read_zenoh_config
from deploy.pki import actor_zenoh_config, add_relay, init_pki, learner_zenoh_config, relay_zenoh_config
from tests.service import safety

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "deploy" / "k8s"
COMPOSE = ROOT / "deploy" / "compose.yaml"
README = ROOT / "deploy" / "README.md"
# the oldest release still in upstream support when these files were written
K8S_VERSION = "1.32.0"
# Secrets hold private keys, so no file in the repository defines them: deploy/README.md creates them with
# kubectl create secret generic from the PKI folder (checked below)
README_SECRETS = {"usfnav-learner-tls", "usfnav-relay-tls", "usfnav-actors-tls", "usfnav-revocations"}
WORKLOADS = ("Deployment", "StatefulSet", "DaemonSet", "Job")


def k8s_files() -> list[Path]:
    """Every manifest; kustomization.yaml is kustomize's, not a Kubernetes object."""
    return sorted(p for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")


def k8s_objects() -> list[dict]:
    return [doc for path in k8s_files() for doc in yaml.safe_load_all(path.read_text()) if doc]


OBJECTS = k8s_objects()


def named(kind: str) -> dict[str, dict]:
    return {o["metadata"]["name"]: o for o in OBJECTS if o["kind"] == kind}


def workloads() -> list[dict]:
    return [o for o in OBJECTS if o["kind"] in WORKLOADS]


def pod(workload: dict) -> dict:
    return workload["spec"]["template"]["spec"]


def containers(workload: dict) -> list[dict]:
    return pod(workload).get("initContainers", []) + pod(workload)["containers"]


def volume(workload: dict, name: str) -> dict:
    return next(v for v in pod(workload)["volumes"] if v["name"] == name)


def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def check_compose(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(path)],
        capture_output=True,
        text=True,
        timeout=safety(3),  # a schema check: a few seconds
    )


def configmap_json5(key: str) -> str:
    return named("ConfigMap")["usfnav-zenoh"]["data"][key]


# --- schemas


@pytest.mark.parametrize("doc", OBJECTS, ids=[f"{o['kind']}/{o['metadata']['name']}" for o in OBJECTS])
def test_every_k8s_object_validates_strictly(doc):
    kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_the_kinds_a_run_needs_are_there():
    kinds = {(o["kind"], o["metadata"]["name"]) for o in OBJECTS}
    assert {
        ("Namespace", "usfnav"),
        ("ConfigMap", "usfnav-zenoh"),
        ("PersistentVolumeClaim", "usfnav-scenes"),
        ("PersistentVolumeClaim", "usfnav-runs"),
        ("Service", "usfnav-learner"),
        ("Deployment", "usfnav-learner"),
        ("Service", "usfnav-actor"),
        ("StatefulSet", "usfnav-actor"),
        ("Service", "usfnav-relay"),
        ("DaemonSet", "usfnav-relay"),
        ("Job", "usfnav-scenes"),
    } <= kinds
    assert all(o["metadata"].get("namespace") == "usfnav" for o in OBJECTS if o["kind"] != "Namespace")


def test_kustomization_lists_every_manifest_but_the_run_once_job():
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert sorted(kustomization["resources"]) == sorted(p.name for p in k8s_files() if p.name != "scenes-job.yaml")
    images = {c["image"].split(":")[0] for w in workloads() for c in containers(w)}
    assert images == {i["name"] for i in kustomization["images"]} == {"usfnav"}


def deployment() -> dict:
    return copy.deepcopy(named("Deployment")["usfnav-learner"])


def unknown_field(doc: dict) -> dict:
    doc["spec"]["template"]["spec"]["containers"][0]["portz"] = [7447]
    return doc


def wordy_replicas(doc: dict) -> dict:
    doc["spec"]["replicas"] = "eight"
    return doc


@pytest.mark.parametrize("breakage", [unknown_field, wordy_replicas])
def test_a_broken_k8s_object_fails(breakage):
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(breakage(deployment()), K8S_VERSION, strict=True)


def test_compose_validates():
    result = check_compose(COMPOSE)
    assert result.returncode == 0, result.stdout + result.stderr


def ports_not_a_list(doc: dict) -> dict:
    doc["services"]["learner"]["ports"] = 7447
    return doc


def depends_on_a_string(doc: dict) -> dict:
    doc["services"]["actor"]["depends_on"] = "learner"
    return doc


@pytest.mark.parametrize("breakage", [ports_not_a_list, depends_on_a_string])
def test_a_broken_compose_file_fails(breakage, tmp_path):
    broken = tmp_path / "compose.yaml"
    broken.write_text(yaml.safe_dump(breakage(compose())))
    assert check_compose(broken).returncode != 0


# --- what the schemas cannot see: names that must agree


def test_workload_selectors_match_their_templates():
    for workload in workloads():
        if workload["kind"] == "Job":
            continue  # a Job's selector is generated
        labels = workload["spec"]["template"]["metadata"]["labels"]
        assert workload["spec"]["selector"]["matchLabels"].items() <= labels.items(), workload["metadata"]["name"]
        assert labels["app.kubernetes.io/name"] == "usfnav"
        assert labels["app.kubernetes.io/component"] in ("learner", "relay", "actor", "scenes")


def test_every_service_selects_a_workload_and_its_ports():
    for name, service in named("Service").items():
        selector = service["spec"]["selector"]
        selected = [w for w in workloads() if selector.items() <= w["spec"]["template"]["metadata"]["labels"].items()]
        assert len(selected) == 1, name
        ports = {p["name"] for c in pod(selected[0])["containers"] for p in c.get("ports", [])}
        assert {p["targetPort"] for p in service["spec"].get("ports", [])} <= ports, name


def test_the_statefulset_is_governed_by_a_headless_service():
    actors = named("StatefulSet")["usfnav-actor"]
    assert named("Service")[actors["spec"]["serviceName"]]["spec"]["clusterIP"] == "None"
    assert actors["spec"]["podManagementPolicy"] == "Parallel"
    learner = named("Deployment")["usfnav-learner"]
    assert learner["spec"]["replicas"] == 1 and learner["spec"]["strategy"] == {"type": "Recreate"}


def test_every_mounted_volume_is_declared_and_every_declared_one_mounted():
    for workload in workloads():
        declared = {v["name"] for v in pod(workload)["volumes"]}
        mounted = {m["name"] for c in containers(workload) for m in c.get("volumeMounts", [])}
        assert mounted == declared, workload["metadata"]["name"]


def references(workload: dict) -> set[tuple[str, str]]:
    """(kind, name) of every ConfigMap, Secret and claim the pod's volumes name."""
    found = set()
    for v in pod(workload)["volumes"]:
        sources = [v] + v.get("projected", {}).get("sources", [])
        for source in sources:
            if "configMap" in source:
                found.add(("ConfigMap", source["configMap"]["name"]))
            if "secret" in source:
                found.add(("Secret", source["secret"].get("secretName") or source["secret"].get("name")))
            if "persistentVolumeClaim" in source:
                found.add(("PersistentVolumeClaim", source["persistentVolumeClaim"]["claimName"]))
    return found


def test_every_referenced_object_exists_or_the_readme_creates_it():
    referenced = set().union(*(references(w) for w in workloads()))
    for kind, name in referenced:
        if kind == "Secret":
            assert name in README_SECRETS, name
        else:
            assert name in named(kind), (kind, name)
    assert {name for kind, name in referenced if kind == "Secret"} == README_SECRETS
    readme = README.read_text()
    for secret in README_SECRETS:
        assert f"kubectl create secret generic {secret} --namespace usfnav" in readme


def test_configmap_items_name_existing_keys():
    data = named("ConfigMap")["usfnav-zenoh"]["data"]
    for workload in workloads():
        for v in pod(workload)["volumes"]:
            for source in [v] + v.get("projected", {}).get("sources", []):
                for item in source.get("configMap", {}).get("items", []):
                    assert item["key"] in data


def test_only_the_init_container_sees_every_actors_key():
    actors = named("StatefulSet")["usfnav-actor"]
    assert volume(actors, "all-actors")["secret"]["secretName"] == "usfnav-actors-tls"
    (init,) = pod(actors)["initContainers"]
    assert "all-actors" in {m["name"] for m in init["volumeMounts"]}
    for container in pod(actors)["containers"]:
        assert {m["name"] for m in container["volumeMounts"]} == {"identity", "scenes"}
    assert volume(actors, "identity")["emptyDir"]["medium"] == "Memory"
    assert {"name": "POD_NAME", "valueFrom": {"fieldRef": {"fieldPath": "metadata.name"}}} in init["env"]
    for workload in workloads():
        assert pod(workload)["automountServiceAccountToken"] is False


def secure_hosts(command: str) -> set[str]:
    """Every host that deploy/README.md's `usfnav secure COMMAND pki ...` lines name in their host option."""
    option = {"init": r"init pki --learner-host", "add-relay": r"add-relay pki \S+ --host"}[command]
    readme = README.read_text()
    return {h for line in re.findall(rf"usfnav secure {option} (\S+)", readme) for h in line.split(",")}


def connect_target(args: list[str]) -> str:
    return args[args.index("--connect") + 1]


def test_the_learner_certificate_names_the_hosts_relays_dial():
    """Relays keep Zenoh's name check on: the host in their --connect must be among init's --learner-host."""
    learner = named("Deployment")["usfnav-learner"]
    service = named("Service")["usfnav-learner"]
    relay = pod(named("DaemonSet")["usfnav-relay"])["containers"][0]["args"]
    assert connect_target(relay) == f"tls/usfnav-learner:{service['spec']['ports'][0]['port']}"
    hosts = secure_hosts("init")
    assert {"usfnav-learner", f"usfnav-learner.{learner['metadata']['namespace']}.svc.cluster.local"} <= hosts
    assert "learner" in hosts  # compose's


def test_actors_dial_the_relay_on_their_own_node_which_its_certificate_names():
    service = named("Service")["usfnav-relay"]
    relays = named("DaemonSet")["usfnav-relay"]
    actor = pod(named("StatefulSet")["usfnav-actor"])["containers"][0]["args"]
    port = service["spec"]["ports"][0]["port"]
    assert connect_target(actor) == f"tls/usfnav-relay:{port}"
    # the Service sends an actor's connection to the relay on the actor's node only, and there is one on each
    assert service["spec"]["internalTrafficPolicy"] == "Local"
    relay = pod(relays)["containers"][0]
    assert relay["args"][:3] == ["relay", "--secure", relay["volumeMounts"][0]["mountPath"]]
    assert relay["args"][relay["args"].index("--listen") + 1] == f"tls/0.0.0.0:{port}"
    hosts = secure_hosts("add-relay")
    assert {"usfnav-relay", f"usfnav-relay.{relays['metadata']['namespace']}.svc.cluster.local"} <= hosts
    assert "relay" in hosts  # compose's


# --- the Zenoh configs in the ConfigMap


CONFIGS = {"learner.json5": learner_zenoh_config, "relay.json5": relay_zenoh_config, "actor.json5": actor_zenoh_config}


@pytest.mark.parametrize("key", CONFIGS)
def test_the_configmap_holds_what_secure_init_writes(key):
    text = configmap_json5(key)
    assert json.loads(text) == CONFIGS[key](), "deploy/pki.py changed: write its output into zenoh-configmap.yaml"
    zenoh.Config.from_json5(text)


@pytest.mark.parametrize(
    "kind, name, secret, folder",
    [
        ("Deployment", "usfnav-learner", "usfnav-learner-tls", "learner"),
        ("DaemonSet", "usfnav-relay", "usfnav-relay-tls", "relays/usfnav-relay"),
    ],
)
def test_the_identity_volume_is_a_folder_secure_init_or_add_relay_would_write(kind, name, secret, folder, tmp_path):
    """The projected volume's files, laid out as the pod sees them, make a config whose TLS paths resolve."""
    workload = named(kind)[name]
    sources = volume(workload, "identity")["projected"]["sources"]
    # the learner also reads the CA's revocation list beside ca.pem, from an optional Secret made once there is one
    optional = [s["secret"] for s in sources if s.get("secret", {}).get("optional")]
    assert [item for s in optional for item in s["items"]] == (
        [{"key": REVOCATION_LIST, "path": REVOCATION_LIST}] if folder == "learner" else []
    )
    sources = [s for s in sources if not s.get("secret", {}).get("optional")]
    paths = {item["path"] for s in sources for item in (s.get("secret") or s.get("configMap"))["items"]}
    assert paths == {"ca.pem", "cert.pem", "key.pem", "zenoh.json5"}
    (projected,) = [s["secret"] for s in sources if "secret" in s]
    (config_map,) = [s["configMap"] for s in sources if "configMap" in s]
    assert projected["name"] == secret
    init_pki(tmp_path / "pki", ["usfnav-learner"], [])
    add_relay(tmp_path / "pki", "usfnav-relay", ["usfnav-relay"])
    for item in projected["items"]:
        (tmp_path / item["path"]).write_bytes((tmp_path / "pki" / folder / item["key"]).read_bytes())
    (json5,) = [item["key"] for item in config_map["items"]]
    (tmp_path / "zenoh.json5").write_text(configmap_json5(json5))
    assert json.loads(configmap_json5(json5)) == json.loads((tmp_path / "pki" / folder / "zenoh.json5").read_text())
    config = read_zenoh_config(tmp_path / "zenoh.json5")
    assert json.loads(config.get_json("transport/link/tls/listen_private_key")) == str(tmp_path / "key.pem")
    args = " ".join(containers(workload)[0]["args"])
    mount = next(m["mountPath"] for m in containers(workload)[0]["volumeMounts"] if m["name"] == "identity")
    assert f"--secure {mount} " in args and " --listen tls/0.0.0.0:" in args


# --- the actors' init container, run here with sh against a real PKI


def actor_secret(pki: Path, folder: Path) -> None:
    """The flat keys of Secret usfnav-actors-tls, as deploy/README.md's loop builds them."""
    folder.mkdir()
    (folder / "ca.pem").write_bytes((pki / "ca.pem").read_bytes())
    for actor in (pki / "actors").iterdir():
        for kind in ("cert", "key"):
            (folder / f"{actor.name}.{kind}.pem").write_bytes((actor / f"{kind}.pem").read_bytes())


def run_init(tmp_path: Path, pod_name: str) -> subprocess.CompletedProcess:
    actors = named("StatefulSet")["usfnav-actor"]
    (init,) = pod(actors)["initContainers"]
    script = init["args"][0]
    for m in init["volumeMounts"]:
        script = script.replace(m["mountPath"], str(tmp_path / m["name"]))
    (tmp_path / "zenoh").mkdir(exist_ok=True)
    (tmp_path / "zenoh" / "actor.json5").write_text(configmap_json5("actor.json5"))
    (tmp_path / "identity").mkdir(exist_ok=True)
    return subprocess.run(
        [*init["command"], script], env={"POD_NAME": pod_name, "PATH": "/usr/bin:/bin"}, capture_output=True, text=True
    )


def test_the_init_container_gives_each_pod_its_own_identity(tmp_path):
    init_pki(tmp_path / "pki", ["usfnav-learner"], ["usfnav-actor-0", "usfnav-actor-1"])
    actor_secret(tmp_path / "pki", tmp_path / "all-actors")
    result = run_init(tmp_path, "usfnav-actor-1")
    assert result.returncode == 0, result.stderr
    identity = tmp_path / "identity"
    assert sorted(p.name for p in identity.iterdir()) == ["ca.pem", "cert.pem", "key.pem", "zenoh.json5"]
    assert certificate_name(identity) == "usfnav-actor-1"  # what actor --secure takes as its name
    assert (identity / "key.pem").stat().st_mode & 0o777 == 0o600
    config = read_zenoh_config(identity / "zenoh.json5")
    assert json.loads(config.get_json("transport/link/tls/connect_private_key")) == str(identity / "key.pem")


def test_the_init_container_names_the_missing_certificate(tmp_path):
    init_pki(tmp_path / "pki", ["usfnav-learner"], ["usfnav-actor-0"])
    actor_secret(tmp_path / "pki", tmp_path / "all-actors")
    result = run_init(tmp_path, "usfnav-actor-7")
    assert result.returncode != 0
    assert result.stderr.strip() == (
        "no certificate for usfnav-actor-7 in Secret usfnav-actors-tls: run usfnav secure add-actor pki "
        "usfnav-actor-7 and update the Secret"
    )
    assert not list((tmp_path / "identity").iterdir())


def test_the_actor_runs_on_the_identity_the_init_container_made():
    actors = named("StatefulSet")["usfnav-actor"]
    (actor,) = pod(actors)["containers"]
    mount = next(m["mountPath"] for m in actor["volumeMounts"] if m["name"] == "identity")
    assert actor["args"][:3] == ["actor", "--secure", mount]
    assert "--name" not in actor["args"] and "--replica" not in actor["args"]  # the name is the pod's CN


# --- compose


def compose_command(service: dict) -> list[str]:
    """The service's command line, through the shell wrapper if it has one ($$ is compose's literal $)."""
    command = service["command"]
    if service.get("entrypoint") == ["sh", "-c"]:
        return shlex.split(command[0].replace("$$", "$"))
    return ["usfnav", *command]


def test_compose_actors_share_one_certificate_and_dial_the_relay_which_dials_the_learner():
    services = compose()["services"]
    actor, relay = compose_command(services["actor"]), compose_command(services["relay"])
    learner = compose_command(services["learner"])
    assert actor[:2] == ["usfnav", "actor"] and "--replica" in actor and "--name" not in actor
    assert relay[:2] == ["usfnav", "relay"] and learner[:3] == ["exec", "usfnav", "learner"]
    for client, server in ((actor, relay), (relay, learner)):
        host, port = connect_target(client).removeprefix("tls/").split(":")
        assert host in services and compose_command(services[host]) == server
        assert server[server.index("--listen") + 1] == f"tls/0.0.0.0:{port}"
    assert services["actor"]["depends_on"] == ["relay"] and services["relay"]["depends_on"] == ["learner"]
    assert services["actor"]["restart"] == "on-failure" and services["actor"]["deploy"]["replicas"] >= 1
    mounts = {v.split(":")[1]: v.split(":")[0] for s in services.values() for v in s["volumes"]}
    assert services["actor"]["volumes"][0] == "../pki/actors/compose-actor:/pki:ro"
    assert services["relay"]["volumes"] == ["../pki/relays/compose-relay:/pki:ro"]
    assert services["learner"]["volumes"][0] == "../pki/learner:/pki:ro"
    assert {c[c.index("--secure") + 1] for c in (actor, relay, learner)} == {"/pki"}
    assert (ROOT / mounts["/data/scenes"].removeprefix("../")).parent == ROOT / "scenes"
    assert "usfnav secure init pki --learner-host learner --actors compose-actor" in COMPOSE.read_text()
    assert "usfnav secure add-relay pki compose-relay --host relay" in COMPOSE.read_text()


# --- the image


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    text = re.sub(r"\\\n", " ", "\n".join(line for line in (ROOT / "Dockerfile").read_text().splitlines()))
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1]) for line in lines]


def dockerignore() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    return [line.strip().rstrip("/") for line in lines if line.strip() and not line.startswith("#")]


def test_every_copy_source_exists_and_reaches_the_build():
    copies = [shlex.split(args) for kind, args in dockerfile_instructions() if kind == "COPY"]
    sources = [s for words in copies for s in [w for w in words if not w.startswith("--")][:-1]]
    assert {"pyproject.toml", "README.md", ".ci/constraints.txt", "common", "actor", "learner", "deploy"} <= set(
        sources
    )
    for source in sources:
        assert (ROOT / source).exists(), source
        assert not any(fnmatch.fnmatch(source, pattern) for pattern in dockerignore()), source


def test_the_default_image_runs_usfnav_on_cpu_torch():
    instructions = dockerfile_instructions()
    last_stage = max(i for i, (kind, _) in enumerate(instructions) if kind == "FROM")
    final = instructions[last_stage:]
    assert final[0][1].endswith("AS cpu")
    assert ("ENTRYPOINT", '["usfnav"]') in final and ("EXPOSE", "7447") in final
    assert ("ARG", "TORCH_INDEX=https://download.pytorch.org/whl/cpu") in final
    install = next(args for kind, args in final if kind == "RUN" and "pip install" in args)
    assert '--extra-index-url "${TORCH_INDEX}" -c .ci/constraints.txt .' in install
    assert any(kind == "FROM" and args.endswith("AS cuda") for kind, args in instructions)
    assert "MUJOCO_GL=egl" in " ".join(args for kind, args in instructions if kind == "ENV")
    packages = " ".join(args for kind, args in instructions if kind == "RUN" and "apt-get" in args).split()
    assert {"libegl1", "libgl1", "libgles2"} <= set(packages)


def test_dockerignore_keeps_data_results_and_keys_out():
    assert {".git", "runs", "scenes", "pki"} <= set(dockerignore())


def test_the_secure_configs_carry_the_multi_host_settings():
    """deploy/zenoh/multi-host.json5 (the open profile across machines) and the secure profile's configs agree."""
    multi_host = zenoh.Config.from_json5((ROOT / "deploy" / "zenoh" / "multi-host.json5").read_text())
    secure = zenoh.Config.from_json5(json.dumps(actor_zenoh_config()))
    keys = ("shared_memory/enabled", "link/tx/lease", "link/tx/keep_alive", "link/rx/max_message_size")
    queue = "link/tx/queue/congestion_control"
    for key in (*keys, f"{queue}/drop/max_wait_before_drop_fragments", f"{queue}/block/wait_before_close"):
        assert secure.get_json(f"transport/{key}") == multi_host.get_json(f"transport/{key}"), key
