"""`revisor up`: start the whole fleet on this machine, stop all of it on Ctrl-C/SIGTERM or ``--duration``.

Starts, each as its own subprocess in its own process group (``revisor ROLE ...``):

1. the hub (``revisor hub``: router + map + scene fusion) listening on ``--listen``; waits for its
   ``hub: listening on ...`` line (so ``tcp/127.0.0.1:0`` works: the real port is read from it);
2. the perception bridges (``revisor perception``): the map's four cameras with overlapping fields of view,
   split over ``--bridges`` processes (default 2);
3. the revision workers (``revisor worker --name wI``; ``--workers N``: N processes in one pool, each vehicle
   served by one live worker, a dead or frozen one's vehicles taken over by the others);
4. the vehicles (``revisor vehicles``): one process per group of up to ``vehicles_per_process`` vehicles
   of the scenario (default scenario: 5 per process, so the default 10 vehicles run in 2 processes), at
   most ``--max-vehicle-processes`` (4) processes: 50 vehicles run as 4 groups of 13;
5. the dashboard (``revisor dashboard --port``) unless ``--no-dashboard``.

Prints the endpoint, the process layout and the dashboard URL. **Supervision**: a child that dies
unexpectedly is logged and started again with the same arguments after a back-off (0.25 s, doubling up to
8 s, reset after 10 s of running; :mod:`hub.supervisor`), the hub included (on the endpoint it really
listened on, so every client reconnects to it by itself); ``--no-restart`` only logs.
Stopping: SIGTERM to every process group (clients first, the hub last), wait, then SIGKILL what is left,
so no process stays behind. Children get SIGKILL if the launcher itself is killed (Linux PDEATHSIG).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from hub.security import DEFAULT_SECRETS_DIR, fleet_subjects, write_client_configs, write_secrets
from hub.supervisor import Backoff
from revisor.errors import InputError
from revisor.fleet_scenarios import DEFAULT_SCENARIO, list_scenarios, load_scenario
from revisor.transport import DEFAULT_ENDPOINT, is_loopback_endpoint, stop_on_signals

HUB_READY_TIMEOUT_S = 15.0
TERM_GRACE_S = 4.0
DASHBOARD_START_S = 30.0  # time to wait for the dashboard to report the URL it bound


def _say(text: str) -> None:
    print(f"revisor up: {text}", flush=True)


try:  # loaded once in the parent: the child, forked from a threaded process, only makes the call
    _LIBC = ctypes.CDLL("libc.so.6", use_errno=True)
except OSError:
    _LIBC = None


def _die_with_parent() -> None:
    """preexec: ask Linux to SIGKILL this child when the launcher dies without stopping it (it was itself
    SIGKILLed). KILL, not TERM: nobody is left to escalate, and a role that hangs on SIGTERM once the router
    is gone would stay behind forever (seen with a perception bridge)."""
    if _LIBC is not None:
        with contextlib.suppress(OSError, AttributeError):
            _LIBC.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1


@dataclass
class Child:
    role: str
    argv: list[str]
    proc: subprocess.Popen
    reported: bool = False
    lines: list[str] = field(default_factory=list)
    capture: bool = False
    started_s: float = field(default_factory=time.monotonic)
    restart_at_s: float | None = None  # when a dead child is due to be started again
    restarts: int = 0
    backoff: Backoff = field(default_factory=Backoff)

    @property
    def pgid(self) -> int:
        return self.proc.pid  # start_new_session: the child leads its own process group


class Launcher:
    def __init__(self, restart: bool = True) -> None:
        self.children: list[Child] = []
        self.stopping = False
        self.restart = restart

    @staticmethod
    def _popen(argv: list[str], capture: bool) -> subprocess.Popen:
        return subprocess.Popen(argv, start_new_session=True, preexec_fn=_die_with_parent,
                                stdout=subprocess.PIPE if capture else None, text=capture or None,
                                bufsize=1 if capture else -1)

    def spawn(self, role: str, args: list[str], capture: bool = False) -> Child:
        argv = [sys.executable, "-m", "hub.cli", *args]
        child = Child(role, argv, self._popen(argv, capture), capture=capture)
        self.children.append(child)
        return child

    def _forward(self, child: Child) -> None:
        """Forward a (re)started captured child's stdout, without waiting for any line."""
        proc = child.proc

        def pump() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                sys.stdout.write(line)
                sys.stdout.flush()

        threading.Thread(target=pump, name=f"{child.role}-stdout", daemon=True).start()

    def wait_line(self, child: Child, prefix: str, timeout_s: float,
                  abort: threading.Event | None = None) -> str | None:
        """Forward a captured child's stdout; return its first line starting with ``prefix`` (or None)."""
        found: list[str] = []
        ready = threading.Event()

        def pump() -> None:
            assert child.proc.stdout is not None
            for line in child.proc.stdout:
                sys.stdout.write(line)
                sys.stdout.flush()
                if not ready.is_set() and line.startswith(prefix):
                    found.append(line.strip())
                    ready.set()
            ready.set()

        threading.Thread(target=pump, name=f"{child.role}-stdout", daemon=True).start()
        deadline = time.monotonic() + timeout_s
        while not ready.wait(0.1) and time.monotonic() < deadline:
            if abort is not None and abort.is_set():  # Ctrl-C / SIGTERM while waiting
                break
        return found[0] if found else None

    def wait_hub(self, hub: Child, timeout_s: float) -> str | None:
        """The endpoint from the hub's ``hub: listening on EP`` line."""
        line = self.wait_line(hub, "hub: listening on ", timeout_s)
        return line.split()[3] if line else None

    def check_children(self) -> None:
        """Log a child that died; with ``restart``, start it again once its back-off has passed."""
        now = time.monotonic()
        for c in self.children:
            rc = c.proc.poll()
            if rc is None or self.stopping:
                continue
            if not c.reported:
                c.reported = True
                ran_s = now - c.started_s
                if not self.restart:
                    _say(f"{c.role} (pid {c.proc.pid}) exited unexpectedly with code {rc}")
                    continue
                delay = c.backoff.delay_after(ran_s)
                c.restart_at_s = now + delay
                _say(f"{c.role} (pid {c.proc.pid}) exited unexpectedly with code {rc} after {ran_s:.1f} s; "
                     f"restarting in {delay:g} s")
            elif c.restart_at_s is not None and now >= c.restart_at_s:
                _signal_group(c.pgid, signal.SIGKILL)  # anything the dead leader left in its group
                c.proc = self._popen(c.argv, c.capture)
                c.started_s, c.restart_at_s, c.reported = now, None, False
                c.restarts += 1
                if c.capture:
                    self._forward(c)
                _say(f"{c.role} restarted (pid {c.proc.pid}, restart {c.restarts})")

    def stop_all(self) -> None:
        """SIGTERM clients first, the hub last; SIGKILL any process group still alive after the grace."""
        self.stopping = True
        hubs = [c for c in self.children if c.role == "hub"]
        clients = [c for c in self.children if c.role != "hub"]
        for group in (clients, hubs):
            for c in group:
                _signal_group(c.pgid, signal.SIGTERM)
            deadline = time.monotonic() + TERM_GRACE_S
            for c in group:
                try:
                    c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    _say(f"{c.role} (pid {c.proc.pid}) ignored SIGTERM: SIGKILL")
        for c in self.children:
            # Also any grandchild left in the group after its leader exited.
            _signal_group(c.pgid, signal.SIGKILL)
            try:
                c.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                _say(f"{c.role} (pid {c.proc.pid}) did not die after SIGKILL")


def _signal_group(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor up", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default=DEFAULT_SCENARIO,
                   help=f"fleet scenario ({', '.join(list_scenarios())})")
    p.add_argument("--vehicles", type=int, default=None, help="fleet size (default: the scenario's vehicles)")
    p.add_argument("--external", action="append", default=[], metavar="ID",
                   help="vehicle whose nominal commands come from an outside planner (repeatable)")
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                   help=f"hub endpoint (default {DEFAULT_ENDPOINT}; port 0 = any free port)")
    p.add_argument("--duration", type=float, default=None, help="stop everything after S seconds")
    p.add_argument("--no-dashboard", action="store_true", help="do not start the dashboard")
    p.add_argument("--dashboard-port", type=int, default=8080, help="dashboard HTTP port (default 8080)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perception noise (reproducible runs)")
    p.add_argument("--bridges", type=int, default=2,
                   help="perception bridge processes, the cameras split among them (default 2)")
    p.add_argument("--vehicles-per-process", type=int, default=None,
                   help="override the scenario's vehicles per vehicle process")
    p.add_argument("--max-vehicle-processes", type=int, default=4,
                   help="at most this many vehicle processes; larger fleets get larger groups (default 4)")
    p.add_argument("--state-hz", type=float, default=50.0, help="vehicle state publication rate (default 50)")
    p.add_argument("--no-perception", action="store_true", help="do not start the perception bridges")
    p.add_argument("--no-worker", action="store_true", help="do not start the revision worker")
    p.add_argument("--workers", type=int, default=1, help="revision worker processes, one pool with failover")
    p.add_argument("--vehicle-stats-dir", default="", help="vehicle processes write stats JSON here at exit")
    p.add_argument("--secure", action="store_true",
                   help="credentials and access control per role (hub.security): the router refuses "
                        "anonymous clients and each role may put only its own keys")
    p.add_argument("--secrets", default=DEFAULT_SECRETS_DIR, metavar="DIR",
                   help=f"with --secure: credentials and client configs (default {DEFAULT_SECRETS_DIR})")
    p.add_argument("--tls", action="store_true",
                   help="with --secure: mutual TLS (a CA and a certificate per role, made with openssl); "
                        "--listen tcp/... becomes tls/...")
    p.add_argument("--tls-host", action="append", default=[], metavar="NAME",
                   help="with --tls: a host name or IP the clients use for the hub (besides localhost)")
    p.add_argument("--insecure", action="store_true",
                   help="allow --listen beyond loopback without --secure (anyone reaching it can drive)")
    p.add_argument("--replay", default=None, metavar="FILE.xml",
                   help="play a CommonRoad recording (lanes, traffic) around an ego (hub.replay_launch)")
    p.add_argument("--ego", default=None, help="with --replay: the recorded vehicle the ego takes over")
    p.add_argument("--loop", action="store_true", help="with --replay: start over at the recording's end")
    p.add_argument("--no-restart", action="store_true",
                   help="do not restart a role that dies (only log it)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.tls and not args.secure:
        print("revisor up: --tls needs --secure", file=sys.stderr)
        return 2
    if args.tls and args.listen.startswith("tcp/"):
        args.listen = "tls/" + args.listen[len("tcp/"):]
    if not (args.secure or args.insecure or is_loopback_endpoint(args.listen)):
        print(f"revisor up: {args.listen} is reachable beyond this host: add --secure (credentials and "
              "access control per role) or, knowingly, --insecure", file=sys.stderr)
        return 2
    if args.replay is not None:
        if args.secure:
            print("revisor up: --replay does not support --secure yet", file=sys.stderr)
            return 2
        from hub import replay_launch

        stop, launcher = stop_on_signals(), Launcher()
        try:
            return replay_launch.run(args, launcher, stop, _say)
        finally:
            launcher.stop_all()
            alive = [c for c in launcher.children if c.proc.poll() is None]
            _say("stopped; no process left" if not alive else f"stopped, but {len(alive)} process(es) left")
    try:
        scenario = load_scenario(args.scenario, args.vehicles, args.external)
    except InputError as exc:
        print(f"revisor up: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    launcher = Launcher(restart=not args.no_restart)
    try:
        return _run(args, scenario, launcher, stop)
    finally:
        launcher.stop_all()
        alive = [c for c in launcher.children if c.proc.poll() is None]
        _say("stopped; no process left" if not alive
             else f"stopped, but {len(alive)} process(es) would not die: {[c.proc.pid for c in alive]}")


def _vehicle_groups(args: argparse.Namespace, scenario) -> list[list[str]]:
    ids = [v.id for v in scenario.vehicles]
    k = args.vehicles_per_process or scenario.vehicles_per_process
    # Each Python process costs a share of the CPU even when idle: beyond --max-vehicle-processes groups,
    # the groups grow instead of multiplying.
    k = max(k, math.ceil(len(ids) / max(1, args.max_vehicle_processes)))
    return [ids[start:start + k] for start in range(0, len(ids), k)]


def _run(args: argparse.Namespace, scenario, launcher: Launcher, stop: threading.Event) -> int:
    groups = _vehicle_groups(args, scenario)
    hub_args = ["hub", "--listen", args.listen, "--map", scenario.map_name]
    secrets = None
    if args.secure:
        subjects = fleet_subjects({f"g{g}": group for g, group in enumerate(groups)}, args.external)
        secrets = write_secrets(args.secrets, [args.listen], subjects,
                                tls_hosts=args.tls_host if args.tls else None)
        hub_args += ["--config", str(secrets["router_config"])]
    hub = launcher.spawn("hub", hub_args, capture=True)
    endpoint = launcher.wait_hub(hub, HUB_READY_TIMEOUT_S)
    if endpoint is None:
        _say(f"the hub did not come up within {HUB_READY_TIMEOUT_S:.0f} s (is {args.listen} in use?)")
        return 1
    configs: dict[str, object] = {}
    if secrets is not None:
        configs = write_client_configs(secrets["dir"], [endpoint], secrets["users"], secrets["tls"])
        _say(f"secure: credentials and one client config per role in {secrets['dir']} (files 0600); "
             f"operator: {configs['dashboard']}"
             + "".join(f"; planner {e}: {configs[f'planner-{e}']}" for e in args.external))

    def cfg(subject: str) -> list[str]:
        return ["--config", str(configs[subject])] if subject in configs else []

    connect = ["--connect", endpoint]
    # A restarted hub must come back where the clients look for it (``--listen ...:0`` picked a port).
    hub.argv[hub.argv.index("--listen") + 1] = endpoint
    _say(f"hub at {endpoint} (scenario {scenario.name}, map {scenario.map_name})")
    layout: list[str] = []
    cameras = [str(c["id"]) for c in scenario.road_map.cameras]
    if args.no_perception:
        layout.append("perception: off (--no-perception)")
    else:
        n = max(1, min(args.bridges, len(cameras) or 1))
        for i in range(n):
            part = cameras[i::n]
            extra = ["--cameras", ",".join(part)] if part else []
            launcher.spawn("perception", ["perception", *connect, *cfg("perception"), *extra, "--seed",
                                          str(args.seed + i), "--name", f"bridge{i}"])
            layout.append(f"perception bridge{i}: cameras {','.join(part) or 'all'}")
    if args.no_worker:
        layout.append("worker: off (--no-worker)")
    else:
        n_workers = max(1, args.workers)
        for i in range(n_workers):
            launcher.spawn("worker", ["worker", *connect, *cfg("worker"), "--name", f"w{i}"])
        layout.append(f"worker: {n_workers} process(es)" + (" in one pool (failover)" if n_workers > 1
                                                              else ""))
    for g, group in enumerate(groups):
        vargs = ["vehicles", *connect, *cfg(f"vehicles-g{g}"), "--scenario", args.scenario, "--ids",
                 ",".join(group), "--name", f"g{g}", "--state-hz", str(args.state_hz)]
        if args.vehicles is not None:
            vargs += ["--vehicles", str(args.vehicles)]
        for ext in args.external:
            vargs += ["--external", ext]
        if args.secure:
            # The access control grants each group the per-vehicle keys of its own vehicles only; a batch key
            # would let a group speak for any id (revisor.contract, "Batches"): per-vehicle keys here.
            vargs.append("--per-vehicle-keys")
        if args.vehicle_stats_dir:
            vargs += ["--stats-out", os.path.join(args.vehicle_stats_dir, f"g{g}.json")]
        launcher.spawn("vehicles", vargs)
        layout.append(f"vehicles g{g}: {','.join(group)}")
    if args.external:
        layout.append(f"external (nominal from outside): {','.join(args.external)}")
    url = None
    dash = None
    if args.no_dashboard:
        layout.append("dashboard: off (--no-dashboard)")
    else:
        dash = launcher.spawn("dashboard", ["dashboard", *connect, *cfg("dashboard"), "--port",
                                            str(args.dashboard_port)], capture=True)
    for line in layout:
        _say(line)
    if dash is not None:
        # viser silently takes the next port when the asked one is busy: report the one it bound.
        line = launcher.wait_line(dash, "dashboard: http", DASHBOARD_START_S, abort=stop)
        url = line.split(" ", 1)[1] if line else (f"(not up after {DASHBOARD_START_S:g} s; asked for port "
                                                  f"{args.dashboard_port})")
    _say(f"endpoint {endpoint}" + (f"  dashboard {url}" if url else "")
         + ("" if args.duration is None else f"  (stopping after {args.duration:g} s)") + "; Ctrl-C stops")
    t_end = None if args.duration is None else time.monotonic() + args.duration
    while not stop.wait(0.2):
        launcher.check_children()
        if t_end is not None and time.monotonic() >= t_end:
            break
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
