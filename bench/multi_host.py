"""A learner and N actor hosts over real, rate-limited links: network namespaces, veth pairs, a bridge, `tc`.

    sudo python bench/multi_host.py --scenes scenes/thesis [--hosts 1,2,4,8] [--links 1,10] [--relay both]
        [--sessions 2] [--actors-per-session 2] [--host-fps 10000] [--envs 256] [--seconds 15] [--warmup 5]
        [--set KEY=VALUE ...] [--logs DIR]

The topology, built once and removed at the end (on an error or Ctrl-C too):
- a "switch" namespace holding a Linux bridge;
- the learner's namespace, one veth pair to the switch: the learner's network card;
- one namespace per actor host, one veth pair each to the switch: that host's card.
Every veth end has a token-bucket filter (`tc ... tbf`) at the link speed, so each card sends at most that
rate (both directions of the learner's card too: its ingress is the switch's egress towards it). Traffic is
plain TCP with Zenoh's shared memory off (deploy/zenoh/multi-host.json5), as between machines.

Each host runs `--sessions` synthetic-actor processes (bench/learner_capacity.py's helpers: real hellos,
credit, stats, one real gradient replayed with the newest version), `--actors-per-session` actors each,
together offering `--host-fps` frames/s: a host's actors act no faster than that, as real actors bound by their
CPUs would. With the relay, each host also runs `usfnav relay` connected to the learner, and its sessions
connect to it on the host's loopback without a Zenoh file, so with shared memory, as deploy/README.md
deploys actors beside a relay; without it, every session connects to the learner itself.

Per (link speed, relay, hosts) it prints one markdown row, measured over `--seconds` after `--warmup`:
offered and absorbed frames/s (what the learner applied), absorbed over hosts x host fps, learner ingress and
egress bytes per applied frame read from its card's counters (/sys/class/net, not from usfnav's own), the
card's ingress and egress in Gbit/s, policy lag, drops and rejections, the learner's CPU and the hosts' (their
relays and synthetic actors together), in cores. A point that fails (a helper that never registers on an
overloaded machine) is a row that says why, and the sweep goes on with the next point.

It needs root (network namespaces and tc); it is a bench, not a test, because on one machine every host,
the learner and the kernel's packet work share the same cores: the learner CPU column says when that, not
the links, is the limit; the hosts' CPU column says how much of the machine the simulated hosts took.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import secrets
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.learner_capacity import (  # noqa: E402
    RUN,
    Helper,
    Learner,
    cpu_seconds,
    lag_cell,
    machine,
    memory_bandwidth,
    parse_list,
)
from common.training.config import ACTOR_MODES, GRADIENTS, ROLLOUTS, load_config, parse_overrides  # noqa: E402
from tests.service import NamespacesUnavailable, Processes, ip  # noqa: E402

INSIDE = "_inside"  # argv[1] of the measuring process, which runs in the learner's namespace
MULTI_HOST = ROOT / "deploy" / "zenoh" / "multi-host.json5"
SUBNET = "10.233.0"
LEARNER_ADDRESS = f"{SUBNET}.1"
PORT = 7447
RELAY_LISTEN = "tcp/127.0.0.1:7448"


@dataclasses.dataclass(frozen=True)
class Topology:
    tag: str
    hosts: int

    @property
    def learner_ns(self) -> str:
        return f"mh-l-{self.tag}"

    @property
    def switch_ns(self) -> str:
        return f"mh-s-{self.tag}"

    def host_ns(self, i: int) -> str:
        return f"mh-h{i}-{self.tag}"

    @property
    def learner_card(self) -> str:
        return "card0"  # the learner's veth end, in its namespace

    def cards(self) -> list[tuple[str, str]]:
        """(namespace, device) of every veth end: the rate limits go on each."""
        ends = [(self.learner_ns, self.learner_card), (self.switch_ns, "to-learner")]
        for i in range(self.hosts):
            ends += [(self.host_ns(i), "card0"), (self.switch_ns, f"to-h{i}")]
        return ends


def run_ip(*args: str) -> None:
    done = ip(*args)
    if done.returncode != 0:
        raise NamespacesUnavailable(f"ip {' '.join(args)}: {done.stderr.strip()}")


@contextlib.contextmanager
def topology(hosts: int) -> Iterator[Topology]:
    """The switch, the learner's namespace and `hosts` host namespaces, each linked to the bridge."""
    net = Topology(secrets.token_hex(2), hosts)
    namespaces = [net.switch_ns, net.learner_ns, *(net.host_ns(i) for i in range(hosts))]
    made = []
    try:
        for ns in namespaces:
            run_ip("netns", "add", ns)
            made.append(ns)
            run_ip("-n", ns, "link", "set", "lo", "up")
        run_ip("-n", net.switch_ns, "link", "add", "bridge0", "type", "bridge")
        run_ip("-n", net.switch_ns, "link", "set", "bridge0", "up")
        ends = [(net.learner_ns, "to-learner", LEARNER_ADDRESS)]
        ends += [(net.host_ns(i), f"to-h{i}", f"{SUBNET}.{10 + i}") for i in range(hosts)]
        for ns, switch_end, address in ends:
            # made in the switch's namespace, one end then moved: names only need to be unique per namespace
            run_ip("-n", net.switch_ns, "link", "add", switch_end, "type", "veth", "peer", "name", "card0", "netns", ns)
            run_ip("-n", net.switch_ns, "link", "set", switch_end, "master", "bridge0")
            run_ip("-n", net.switch_ns, "link", "set", switch_end, "up")
            run_ip("-n", ns, "addr", "add", f"{address}/24", "dev", "card0")
            run_ip("-n", ns, "link", "set", "card0", "up")
        yield net
    finally:
        for ns in made:
            ip("netns", "del", ns)  # removes its veth ends, and so the pairs


def limit_links(net: Topology, gbit: float) -> None:
    """Every card sends at most `gbit` Gbit/s; the bucket holds 10 ms of it, the queue 50 ms more."""
    rate = int(gbit * 1e9)
    burst = max(rate // 8 // 100, 256 * 1024)
    for ns, device in net.cards():
        done = subprocess.run(
            ["tc", "-n", ns, "qdisc", "replace", "dev", device, "root", "tbf", "rate", f"{rate}bit", "burst",
             str(burst), "latency", "50ms"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
        if done.returncode != 0:
            raise NamespacesUnavailable(f"tc on {device} in {ns}: {done.stderr.strip()}")


def card_bytes(device: str) -> tuple[int, int]:
    """(received, sent) bytes of a network device of this namespace, from the kernel's counters."""
    stats = Path("/sys/class/net") / device / "statistics"
    return int((stats / "rx_bytes").read_text()), int((stats / "tx_bytes").read_text())


# --- inside the learner's namespace: one process measures every point of one link speed -------------------------
def measure_point(job: dict, mode: str, hosts: int, relay: bool, folder: Path) -> dict:
    args = argparse.Namespace(**job["args"])
    processes = Processes(folder)
    helpers: list[Helper] = []
    relays: list[subprocess.Popen] = []
    learner = None
    endpoint = f"tcp/{LEARNER_ADDRESS}:{PORT}"
    try:
        learner = Learner(mode, args, folder, processes, endpoint=endpoint, zenoh_config_file=args.zenoh_config)
        per_session = args.host_fps / args.sessions
        for h in range(hosts):
            prefix = ("ip", "netns", "exec", job["host_ns"][h])
            if relay:
                relays.append(
                    processes.start(
                        f"relay-{h}",
                        "relay",
                        "--connect",
                        endpoint,
                        "--listen",
                        RELAY_LISTEN,
                        "--zenoh-config",
                        args.zenoh_config,
                        prefix=prefix,
                    )
                )
            for s in range(args.sessions):
                names = [f"h{h}-s{s}-a{a}" for a in range(args.actors_per_session)]
                helper_job = {
                    "endpoint": RELAY_LISTEN if relay else endpoint,
                    # behind a relay, as deploy/README.md deploys them: no file, so shared memory with the relay
                    "zenoh_config": None if relay else args.zenoh_config,
                    "run": RUN,
                    "mode": mode,
                    "envs": args.envs,
                    "credit": True,
                    "names": names,
                    "frames_per_second": per_session,
                }
                helpers.append(Helper(helper_job, folder / f"helper-h{h}-s{s}.log", prefix=prefix))
        ready = [h.receive(300, "registering and building its update") for h in helpers]
        frames_per_update = ready[0]["frames_per_update"]
        for h in helpers:
            h.send("go")
        learner.wait(args.warmup)
        hosts_pids = [r.pid for r in relays] + [h.process.pid for h in helpers]
        start, bytes0, cpu0, t0 = learner.status(), card_bytes(job["card"]), cpu_seconds(learner.pid), time.time()
        hosts_cpu0 = sum(map(cpu_seconds, hosts_pids))
        learner.wait(args.seconds)
        end, bytes1, cpu1, t1 = learner.status(), card_bytes(job["card"]), cpu_seconds(learner.pid), time.time()
        hosts_cpu1 = sum(map(cpu_seconds, hosts_pids))
        for h in helpers:
            h.send("stop")
        for h in helpers:
            h.receive(30, "reporting its counts")
        seconds = t1 - t0
        frames = end.frames - start.frames
        dropped = sum(end.dropped.values()) - sum(start.dropped.values())
        rejected = sum(end.rejected.values()) - sum(start.rejected.values())
        received, sent = bytes1[0] - bytes0[0], bytes1[1] - bytes0[1]
        return {
            "mode": mode,
            "link_gbit": job["gbit"],
            "relay": relay,
            "hosts": hosts,
            "sessions": args.sessions * hosts,
            "actors": args.sessions * args.actors_per_session * hosts,
            "offered": args.host_fps * hosts,
            "frames_per_second": frames / seconds,
            "ingress_per_frame": received / max(frames, 1),
            "egress_per_frame": sent / max(frames, 1),
            "ingress_gbit": received * 8 / seconds / 1e9,
            "egress_gbit": sent * 8 / seconds / 1e9,
            "lag": end.policy_lag,
            "dropped": dropped,
            "rejected": rejected,
            "frames_per_update": frames_per_update,
            "bytes_per_update": ready[0]["bytes_per_update"],
            "learner_cores": (cpu1 - cpu0) / seconds,
            "hosts_cores": (hosts_cpu1 - hosts_cpu0) / seconds,  # the hosts' relays and synthetic actors
            "load_average": os.getloadavg()[0],
        }
    finally:
        for h in helpers:
            h.kill()
        if learner is not None:
            learner.close()
        processes.close()


def inside_main(job: dict) -> None:
    """Every (mode, relay, hosts) point of one link speed; one JSON line per result on stdout."""
    points = [(mode, relay, hosts) for mode in job["modes"] for relay in job["relays"] for hosts in job["hosts"]]
    for mode, relay, hosts in points:
        name = f"{mode}, {job['gbit']:g} Gbit/s, {'relay' if relay else 'no relay'}, {hosts} hosts"
        print(f"  {name}: starting", file=sys.stderr, flush=True)
        with contextlib.ExitStack() as stack:
            if job["logs"]:
                folder = Path(job["logs"]) / f"{mode}-{job['gbit']:g}g-{'relay' if relay else 'direct'}-{hosts}"
                folder.mkdir(parents=True, exist_ok=True)
            else:
                folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="multi-host-")))
            try:
                result = measure_point(job, mode, hosts, relay, folder)
            except Exception as exc:  # one point's failure (a helper that timed out under overload) ends no other
                print(f"  {name}: failed: {exc}", file=sys.stderr, flush=True)
                result = {"mode": mode, "link_gbit": job["gbit"], "relay": relay, "hosts": hosts}
                result["failed"] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(json.dumps(result), flush=True)
        print(f"  {row(result)}", file=sys.stderr, flush=True)


# --- the report ------------------------------------------------------------------------------------------------
HEADER = (
    "| mode | link | relay | hosts | actors (sessions) | offered frames/s | absorbed frames/s | of linear "
    "| ingress B/frame | egress B/frame | card in / out Gbit/s | lag mean / max | dropped | rejected | learner CPU "
    "| hosts' CPU |"
)


def row(r: dict) -> str:
    point = f"| {r['mode']} | {r['link_gbit']:g} Gbit/s | {'yes' if r['relay'] else 'no'} | {r['hosts']} "
    if "failed" in r:
        return point + f"| failed: {r['failed'].replace('|', '/')} " + "| " * (HEADER.count("|") - 6) + "|"
    return (
        point + f"| {r['actors']} ({r['sessions']}) "
        f"| {r['offered']:,.0f} | {r['frames_per_second']:,.0f} | {r['frames_per_second'] / r['offered']:.2f} "
        f"| {r['ingress_per_frame']:,.0f} | {r['egress_per_frame']:,.0f} "
        f"| {r['ingress_gbit']:.2f} / {r['egress_gbit']:.2f} | {lag_cell(r['lag'])} | {r['dropped']:,} "
        f"| {r['rejected']:,} | {r['learner_cores']:.2f} | {r['hosts_cores']:.2f} |"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, prog="multi_host.py"
    )
    parser.add_argument("--scenes", type=Path, required=True, help="the learner's scene folder (e.g. scenes/thesis)")
    parser.add_argument(
        "--hosts", default="1,2,4,8", help="comma-separated numbers of actor hosts (default: %(default)s)"
    )
    parser.add_argument(
        "--modes", default="gradients,rollouts", help="comma-separated actor modes (default: %(default)s)"
    )
    parser.add_argument("--links", default="1,10", help="comma-separated link speeds in Gbit/s (default: %(default)s)")
    parser.add_argument(
        "--relay",
        choices=("both", "on", "off"),
        default="both",
        help="measure with a `usfnav relay` per host, without, or both (default: %(default)s)",
    )
    parser.add_argument(
        "--sessions", type=int, default=2, help="synthetic-actor processes per host (default: %(default)s)"
    )
    parser.add_argument(
        "--actors-per-session",
        type=int,
        default=2,
        help="actors each synthetic process simulates (default: %(default)s)",
    )
    parser.add_argument(
        "--host-fps", type=float, default=10_000, help="frames/s each host's actors offer (default: %(default)s)"
    )
    parser.add_argument("--envs", type=int, help="envs of each actor (default: the run's actor_envs)")
    parser.add_argument("--seconds", type=float, default=15.0, help="measured window per point (default: %(default)s)")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds of load before it (default: %(default)s)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a learner config override (repeatable)"
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=MULTI_HOST,
        help="the Zenoh config of the learner, the relays and the actors (default: deploy/zenoh/multi-host.json5)",
    )
    parser.add_argument("--logs", type=Path, help="keep each point's logs under this folder")
    return parser


def measure_inside(net: Topology, job: dict) -> subprocess.CompletedProcess:
    """One link speed's points, measured by a process in the learner's namespace. On Ctrl-C it has the
    terminal's SIGINT too: it is given the time to kill what it started before the namespaces go."""
    command = ["ip", "netns", "exec", net.learner_ns, sys.executable, __file__, INSIDE, json.dumps(job)]
    with subprocess.Popen(command, stdout=subprocess.PIPE, text=True) as inside:
        try:
            stdout, _ = inside.communicate()
        except KeyboardInterrupt:
            inside.send_signal(signal.SIGINT)
            try:
                inside.wait(timeout=60)
            finally:
                inside.kill()
            raise
    return subprocess.CompletedProcess(command, inside.returncode, stdout)


def main() -> int:
    parser = build_parser()
    args = parser.parse_args()
    try:
        host_counts = parse_list(args.hosts, int, "--hosts")
        links = parse_list(args.links, float, "--links")
        modes = parse_list(args.modes, str, "--modes")
        config = load_config(None, parse_overrides(args.set))
    except (argparse.ArgumentTypeError, ValueError) as exc:
        parser.error(str(exc))
    if not modes or not set(modes) <= set(ACTOR_MODES):
        parser.error(f"--modes: expected some of {', '.join(ACTOR_MODES)}, got {args.modes!r}")
    if not host_counts or min(host_counts) < 1 or not links or min(links) <= 0:
        parser.error("--hosts and --links: expected positive numbers")
    if args.sessions < 1 or args.actors_per_session < 1 or args.host_fps <= 0 or args.seconds <= 0:
        parser.error("--sessions, --actors-per-session, --host-fps and --seconds must be positive")
    if not args.scenes.is_dir():
        parser.error(f"--scenes: {args.scenes} is not a folder (usfnav scenes build --preset thesis --out DIR)")
    args.envs = args.envs or config.actor_envs
    relays = {"both": [False, True], "on": [True], "off": [False]}[args.relay]
    print("# Multi-host capacity")
    print(f"- machine: {machine()}")
    print(f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}")
    print(f"- command: {shlex.join(['python', *sys.argv])}")
    print(f"- memory bandwidth: {memory_bandwidth():.1f} GB/s")
    print(
        f"- learner: {config.agent}, history {config.history}, learner_batch {config.learner_batch}, updates in "
        f"flight {config.updates_in_flight(GRADIENTS)} (gradients) and {config.updates_in_flight(ROLLOUTS)} "
        f"(rollouts), {config.wire_precision} wire; scenes {args.scenes}"
    )
    print(
        f"- each host: {args.sessions} sessions x {args.actors_per_session} actors of {args.envs} envs, offering "
        f"{args.host_fps:,.0f} frames/s; {args.warmup:g} s warm-up, {args.seconds:g} s measured per point",
        flush=True,
    )
    results = []
    began = time.monotonic()
    try:
        with topology(max(host_counts)) as net:
            for gbit in links:
                limit_links(net, gbit)
                job = {
                    "gbit": gbit,
                    "hosts": host_counts,
                    "relays": relays,
                    "modes": modes,
                    "host_ns": [net.host_ns(i) for i in range(net.hosts)],
                    "card": net.learner_card,
                    "logs": str(args.logs.resolve()) if args.logs else None,
                    "args": {
                        **vars(args),
                        "scenes": str(args.scenes.resolve()),
                        "zenoh_config": str(args.zenoh_config.resolve()),
                        "logs": None,
                    },
                }
                inside = measure_inside(net, job)
                results += [json.loads(line) for line in inside.stdout.splitlines() if line.startswith("{")]
                if inside.returncode != 0:  # its points measured so far are kept; the next speed is measured
                    print(f"the measurement at {gbit:g} Gbit/s failed (exit {inside.returncode}); see above")
    except NamespacesUnavailable as exc:
        sys.exit(f"multi_host.py needs root to make network namespaces and rate limits: {exc}")
    except KeyboardInterrupt:
        print("interrupted: the namespaces are removed; the points measured so far:")
    print()
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    for r in results:
        print(row(r))
    if results:
        print()
        measured = [r for r in results if "failed" not in r]
        for mode, r in {r["mode"]: r for r in measured}.items():
            print(f"- one {mode} update: {r['frames_per_update']} frames, {r['bytes_per_update']:,} bytes on the wire")
        if measured:
            ends = ", ".join(f"{r['load_average']:.1f}" for r in measured)
            print(f"- load average (1 min) at each measured point's end: {ends}")
    print(f"\n{len(results)} points in {time.monotonic() - began:.0f} s")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == INSIDE:
        inside_main(json.loads(sys.argv[2]))
    else:
        sys.exit(main())
