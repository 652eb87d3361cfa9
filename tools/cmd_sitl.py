"""``dualbeacon sitl SCENARIO.yaml --out DIR``: the multi-process software-in-the-loop run.

Starts, in this order, the recorder, one firmware per car, the remote and the
plant, all on one CAN bus (python-can) and one Zenoh mesh on 127.0.0.1, and
supervises them (``tools/supervise.py``):

- Ctrl-C or SIGTERM stops every child cleanly (the recorder finishes its file);
- a child's death is an event (the launcher's log and the run's ``/events``), and the restart policy
  (``--restart``, like systemd's ``Restart=``) starts it again, up to a start limit; the run goes on;
- only the plant's death ends the run early: without it there are no cars;
- the scenario's ``faults:`` and ``--fault`` kill or pause children on the plant's clock (``base/faults.py``);
- when the plant has run the scenario's duration, the others are stopped, the recorder's parts and the
  launcher's events become ``DIR/run.mcap`` (``tools/runparts.py``), and ``DIR/summary.json`` and the
  figures are written, as ``sim`` does. The exit code is 0 when every child ended cleanly (a fault asked
  for is not a failure) and every claim held (judged on a run of the scenario's full duration).

``--bus auto`` picks socketcan on vcan0 when it exists, otherwise python-can's
udp_multicast inside a private network namespace this command makes for itself
and its children, otherwise fails (the virtual bus cannot cross processes).
"""
from __future__ import annotations

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import IO, Callable

from base.errors import ChildProcessFailed, ConfigError, EnvironmentUnavailable
from base.faults import Fault, parse_fault_args, targets_of
from base.config import Scenario, load_scenario
from sim_plant.params import truths_for
from base.procargs import cpu_list, nice_value, slice_us
from tools.supervise import PlantClock, RestartPolicy, Supervisor, how_it_ended

#: how often the launcher looks at its children and its fault schedule [s]
POLL_S = 0.01
STOP_GRACE_S = 10.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario YAML")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--lockstep", action="store_true", help="deterministic: the plant steps once all commands arrived")
    p.add_argument("--speed", type=float, default=1.0, help="real-time mode: this many times faster than real time")
    p.add_argument("--bus", default="auto", metavar="auto|INTERFACE[:CHANNEL]",
                   help="CAN bus shared by all processes (default auto)")
    from comms import security  # --keys DIR | --insecure (neither: throwaway keys in OUT/keys)

    security.add_arguments(p)
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder (no run.mcap)")
    p.add_argument("--firmware-python", default=None, metavar="PYTHON",
                   help="run each firmware as `PYTHON -P -m firmware_py` (e.g. a car's own install, "
                        "pip install '.[car]'), not from this checkout; with --spawn exec")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--lockstep-timeout", type=float, default=3.0, help="lockstep wait bound [s]")
    p.add_argument("--ready-timeout", type=float, default=60.0,
                   help="how long the plant and firmware wait for each other at start-up [s] (raise it on slow "
                        "machines, e.g. an emulated guest)")
    p.add_argument("--spawn", choices=("exec", "fork"), default="exec",
                   help="start each process as a fresh interpreter (exec, default) or fork it from this one "
                        "after the imports (fork: saves each process's start-up, ~1 s here and about a "
                        "minute in the emulated vcan guest; `ps` then shows the launcher's command line)")
    p.add_argument("--control-nice", type=nice_value, default=CONTROL_NICE, metavar="N",
                   help="real-time mode, normal scheduling: the firmwares at nice N, the plant (the cars' "
                        f"hardware) at 2N, at least -20 (default {CONTROL_NICE}; below 0 needs root, else they run at 0); "
                        "the recorder runs at +10")
    p.add_argument("--control-slice-us", type=slice_us, default=CONTROL_SLICE_US, metavar="US",
                   help="real-time mode, normal scheduling: the firmwares' and the plant's EEVDF scheduling "
                        f"slice (Linux 6.12+), so each wakes at its deadline without waiting out another "
                        f"process's slice (default {CONTROL_SLICE_US:g} us; 0: the kernel's, 3 ms)")
    p.add_argument("--firmware-cpus", type=cpu_list, default=None, metavar="LIST",
                   help="real time: pin the firmwares to these CPUs (taskset -c style, e.g. 1); default: unpinned. "
                        "With --plant-cpus on other CPUs, the plant no longer preempts a firmware's cycle "
                        "(docs/sitl.md: lower p99, but a stall of those CPUs stops every firmware)")
    p.add_argument("--plant-cpus", type=cpu_list, default=None, metavar="LIST",
                   help="real time: pin the plant to these CPUs; default: unpinned")
    p.add_argument("--restart", choices=("no", "on-failure"), default="on-failure",
                   help="restart a child that died (a non-zero exit code or a signal), as systemd's Restart= "
                        "(default on-failure); never the plant (its death ends the run), the remote (its script "
                        "would start again from t = 0) or, in lockstep, a firmware")
    p.add_argument("--restart-backoff", type=float, default=0.5, metavar="S",
                   help="wait S before the first restart, twice as long before each further one in the window "
                        "(default 0.5 s)")
    p.add_argument("--start-limit", default="3/30", metavar="N/S",
                   help="at most N restarts of a child within S seconds; its next death leaves it down "
                        "(default 3/30)")
    p.add_argument("--fault", action="append", default=None, metavar="T:ACTION:PROCESS[:DURATION]",
                   help="inject a fault at plant time T [s]: kill (SIGKILL) or pause (SIGSTOP for DURATION s, "
                        "then SIGCONT) a process: firmware-<id>, remote, recorder or plant (repeatable; "
                        "added to the scenario's faults:)")
    p.add_argument("--rt-priority", type=int, default=CONTROL_RT_PRIORITY, metavar="N",
                   help="real-time mode: run the firmwares' control loops under SCHED_FIFO priority N and the "
                        "plant's at N+10, each process's I/O threads one below "
                        f"(default {CONTROL_RT_PRIORITY}; needs root or CAP_SYS_NICE, else each falls back to "
                        "--control-nice and --control-slice-us and says so); 0: normal scheduling")


class ForkedProcess:
    """A child forked from this interpreter, running ``dualbeacon <argv>``: the part of Popen the supervisor uses.

    The child skips the interpreter's start-up and imports (the launcher has done them, and loaded
    the compiled kernels): ~1 s per process here, about a minute under the vcan guest's emulated CPU.
    It is otherwise the process ``exec`` starts: own session, stdout and stderr to its log, stdin
    from /dev/null, default signal handlers, ``env`` as its environment.
    """

    def __init__(self, argv: list[str], log: IO[bytes], env: dict[str, str]) -> None:
        from comms.session import zenoh_started_here

        if zenoh_started_here():
            raise EnvironmentUnavailable(
                f"cannot fork `dualbeacon {' '.join(argv[:1])}`: this process has opened a Zenoh session, and "
                "Zenoh's runtime does not survive fork() (the child's Zenoh calls would hang); use --spawn exec")
        self.args = argv
        self.returncode: int | None = None
        sys.stdout.flush()
        sys.stderr.flush()
        self.pid = os.fork()
        if self.pid == 0:
            _forked_child(argv, log.fileno(), env)

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.005)
        return self.returncode  # type: ignore[return-value]

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _forked_child(argv: list[str], log_fd: int, env: dict[str, str]) -> None:
    """Body of a forked child: become ``dualbeacon <argv>`` and exit with its code (never returns)."""
    code = 1
    try:
        os.setsid()
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.environ.clear()
        os.environ.update(env)
        # fresh text streams on the new fds (whatever sys.stdout was in the launcher, e.g. a test's capture)
        sys.stdin = open(0, "r", closefd=False)  # noqa: SIM115
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        from tools import cli

        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - report like an interpreter would, then exit
        import traceback

        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


#: how a child runs the ``dualbeacon`` command line (exec); a forked child runs what follows it
CLI = (sys.executable, "-m", "tools.cli")


@dataclass
class Child:
    """A supervised child process (``argv`` is :data:`CLI` + ``<command> ...``)."""

    name: str
    argv: list[str]
    log_path: pathlib.Path
    proc: subprocess.Popen | ForkedProcess | None = None
    log: IO[bytes] | None = field(default=None, repr=False)

    def start(self, env: dict[str, str], fork: bool = False) -> None:
        self.log = self.log_path.open("wb")
        if fork:
            if tuple(self.argv[:len(CLI)]) != CLI:
                raise ValueError(f"a forked child runs a dualbeacon command, not {self.argv!r}")
            self.proc = ForkedProcess(self.argv[len(CLI):], self.log, env)
        else:
            self.proc = subprocess.Popen(self.argv, stdout=self.log, stderr=subprocess.STDOUT, env=env,
                                         start_new_session=True)

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"    {line}" for line in lines[-n:])

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout_s: float) -> int | None:
        if self.proc is None:
            return None
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def resolve_bus(arg: str) -> tuple[str, str]:
    """``(interface, channel)`` every process will use; enters a private netns for udp_multicast.

    As root that is a network namespace made in place; as another user, a user and network namespace
    made by re-running this ``dualbeacon sitl`` command under ``unshare`` (:mod:`hal.netns`): then this
    call does not return in this process, and returns in the re-run one.

    Raises
    ------
    EnvironmentUnavailable
        When no bus can be shared between processes here (the message names the three ways to get one).
    """
    from hal import netns
    from hal.bus import CanConfig, resolve_auto

    if arg == "auto":
        iface, chan, reason = resolve_auto(CanConfig())
        print(f"dualbeacon sitl: bus {iface}:{chan} ({reason})", file=sys.stderr, flush=True)
    else:
        iface, _, chan = arg.partition(":")
        from hal.bus import DEFAULT_CHANNELS

        chan = chan or DEFAULT_CHANNELS.get(iface, "")
    if iface == "virtual":
        raise EnvironmentUnavailable(
            "the virtual bus cannot connect separate processes; "
            + netns.no_shared_bus_message(netns.netns_unavailable_reason(), netns.userns_unavailable_reason()))
    if iface != "udp_multicast":
        return iface, chan
    if netns.in_user_netns():
        netns.enter_private_netns()
        print("dualbeacon sitl: entered a private user and network namespace for udp_multicast (unprivileged; "
              "loopback only; nothing reaches the host's network)", file=sys.stderr, flush=True)
    elif not netns.in_private_netns():
        root_reason = netns.netns_unavailable_reason()
        if root_reason is None:
            netns.enter_private_netns()
            print("dualbeacon sitl: entered a private network namespace for udp_multicast (loopback only; "
                  "nothing reaches the host's network)", file=sys.stderr, flush=True)
        else:
            user_reason = netns.userns_unavailable_reason()
            if user_reason is not None or sys.argv[1:2] != ["sitl"]:
                raise EnvironmentUnavailable(
                    "udp_multicast needs a private network namespace; "
                    + netns.no_shared_bus_message(root_reason, user_reason or "only `dualbeacon sitl` can re-run "
                                                  "itself in one"))
            print("dualbeacon sitl: not root: re-running in a private user and network namespace "
                  "(unshare --user --map-root-user --net)", file=sys.stderr, flush=True)
            netns.reexec_in_user_netns([*CLI, *sys.argv[1:]])
    return iface, chan


def _host_user() -> str:
    """The user running this, as a limits.conf domain: the host's name for it, else ``uid:uid`` (inside a
    user namespace this process is root, mapped from that user: ``/proc/self/uid_map``)."""
    import pwd

    uid = os.getuid()
    try:
        inner, outer, _ = pathlib.Path("/proc/self/uid_map").read_text().split()[:3]
        uid = int(outer) + uid - int(inner)
    except (OSError, ValueError):
        pass
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return f"{uid}:{uid}"


def scheduling_notice(args: argparse.Namespace) -> str | None:
    """Real time without SCHED_FIFO: what the run loses and how to grant it (None when it is permitted).

    Probed on the calling thread at the plant's priority (the highest the run asks for), then put
    back as it was at once.
    """
    from hal import netns

    if args.lockstep or args.rt_priority <= 0:
        return None
    wanted = args.rt_priority + 10
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(wanted))
    except OSError as exc:
        why = exc.strerror or str(exc)
    else:
        os.sched_setscheduler(0, policy, param)
        return None
    import resource

    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    limit = "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    py = os.path.realpath(sys.executable)
    cap = ("(a capability does not reach the host's scheduler from the user namespace this run is in: "
           "with vcan0 it does)" if netns.in_user_netns() else "(every user of that interpreter gets it)")
    return (f"no SCHED_FIFO here ({why}; rtprio limit {limit}, the plant asks for {wanted}): the firmwares and "
            "the plant run under normal scheduling (a raised nice value where permitted, and a short slice), so a "
            "busy machine can hold a control cycle past its deadline, and 3 missed periods fault a car. To grant "
            "it: a line "
            f"`{_host_user()} - rtprio {wanted}` in /etc/security/limits.d/dualbeacon.conf (then log in again; "
            f"`ulimit -r` shows it), or `sudo setcap cap_sys_nice+ep {py}` {cap}; or run as root")


#: real-time mode: the recorder yields the CPU to the control processes (it has socket buffers and a
#: write queue to catch up from); the loop's deadlines come first, as a flight stack's logger runs
#: last. Lockstep has no deadlines, and a starved recorder would only fall behind the whole run.
RECORDER_NICE = 10
#: Real time: the firmwares' SCHED_FIFO priority; the plant's is 10 above (see --rt-priority).
CONTROL_RT_PRIORITY = 20
#: Real time, normal scheduling: the firmwares' nice value; the plant's is twice it (see --control-nice).
CONTROL_NICE = -5
#: Real time: the firmwares' and the plant's scheduling slice [us] (see base/realtime.py).
CONTROL_SLICE_US = 100.0


def faulted_cars(logs: pathlib.Path) -> list[str]:
    """The exit lines of the firmwares that ended in FAULT (``firmware-*.log`` in ``logs``), in name order.

    A run whose cars fault still ends normally (the plant paces it); this says so at the end, and
    ``dualbeacon report`` says when and why under "what happened".
    """
    out = []
    for path in sorted(logs.glob("firmware-*.log")):
        try:
            lines = path.read_text(errors="replace").splitlines()
        except OSError:
            continue
        last = next((ln for ln in reversed(lines) if ": stopped at step " in ln), None)
        if last is not None and " in FAULT" in last:
            out.append(last.split("; overruns")[0].strip())
    return out


def staggered_phases_ms(n: int, period_ms: float, first_ms: float = 1.0,
                        step_ms: float = 1.2) -> list[float]:
    """Sensor phases [ms] for ``n`` firmwares that share one machine: ``first_ms``, then ``step_ms`` apart,
    squeezed to end by 70 % of the period (each cycle's command must still reach its driver within it).

    On one machine, cars phased alike all wake at the same instant, with the plant's sensor burst, and
    queue for the cores; staggered, they take turns (overruns went from 0.2-0.4 % to 0.13 % on 2 cores).
    """
    if n <= 1:
        return [first_ms] * n
    step = min(step_ms, (0.7 * period_ms - first_ms) / (n - 1))
    return [round(first_ms + i * step, 3) for i in range(n)]


def build_children(sc: Scenario, scenario_path: str, out: pathlib.Path, args: argparse.Namespace, iface: str,
                   chan: str) -> list[Child]:
    from comms.session import loopback_mesh

    py = list(CLI)
    bus = f"{iface}:{chan}" if chan else iface
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    names = (["recorder"] if not args.no_record else []) + [f"firmware-{r}" for r in sc.robot_ids] + ["remote", "plant"]
    mesh = loopback_mesh(len(names))
    from tools.keys import security_args  # every child gets the same --keys DIR or --insecure

    sec = security_args(args, sc, out)
    zen = {n: [*(x for ep in m.listen for x in ("--zenoh-listen", ep)),
               *(x for ep in m.connect for x in ("--zenoh-connect", ep)), *sec] for n, m in zip(names, mesh)}
    common = ["--duration", repr(sc.duration_s), "--seed", str(sc.seed)]
    wait = ([] if args.no_record else ["--wait-peer", "recorder"]) + ["--ready-timeout", repr(args.ready_timeout)]
    # Real time: SCHED_FIFO, the plant (the cars' physics and sensor nodes) above the firmwares; where
    # that is refused, a raised nice value and a short slice (docs/sitl.md, "Real time"). The recorder
    # runs at normal scheduling, niced: it is the heaviest process and catches up from its buffers.
    rt = 0 if args.lockstep else args.rt_priority
    prio = {"plant": rt + 10 if rt else 0, "firmware": rt, "recorder": 0}
    cn = 0 if args.lockstep else args.control_nice
    nice = {"plant": max(-20, min(19, 2 * cn)), "firmware": cn}   # cn is -20..19 (nice_value)
    slice_arg = ["--slice-us", repr(args.control_slice_us)] if not args.lockstep else []
    pins = {who: ["--cpus", ",".join(map(str, sorted(cpus)))] if cpus and not args.lockstep else []
            for who, cpus in (("firmware", args.firmware_cpus), ("plant", args.plant_cpus))}
    # lockstep: throughput only; no process preempts another on waking (base/realtime.py)
    batch = ["--batch"] if args.lockstep else []
    kids = []
    if not args.no_record:
        kids.append(Child("recorder", [*py, "record", "--scenario", scenario_path, "--out", str(out / "run.mcap"),
                                       "--bus", bus, "--rt-priority", str(0 if args.lockstep else prio["recorder"]),
                                       "--nice", str(0 if args.lockstep else RECORDER_NICE), *batch,
                                       "--run-duration", repr(sc.duration_s), "--run-seed",
                                       str(sc.seed), "--run-mode", "lockstep" if args.lockstep else "realtime",
                                       *zen["recorder"]], logs / "recorder.log"))
    mode = ["--lockstep", "--lockstep-timeout", repr(args.lockstep_timeout), *batch] if args.lockstep else \
        ["--speed", repr(args.speed), "--rt-priority", str(prio["firmware"]), "--nice", str(nice["firmware"]), *slice_arg,
         *pins["firmware"]]
    phases = staggered_phases_ms(len(sc.robot_ids), 1e3 / sc.rates.control_hz)
    for r, phase in zip(sc.robot_ids, phases):
        n = f"firmware-{r}"
        stagger = [] if args.lockstep else ["--sensor-phase-ms", repr(phase)]
        fw = [args.firmware_python, "-P", "-m", "firmware_py"] if args.firmware_python else [*py, "firmware"]
        kids.append(Child(n, [*fw, "--scenario", scenario_path, "--robot", r, "--arm", "--bus", bus,
                              *common, *mode, *stagger, *wait, *zen[n]], logs / f"{n}.log"))
    remote_mode = ["--lockstep"] if args.lockstep else ["--wait-peer", "plant"]
    kids.append(Child("remote", [*py, "remote", "--scenario", scenario_path, "--duration", repr(sc.duration_s + 5.0),
                                 *remote_mode, *zen["remote"]], logs / "remote.log"))
    plant_mode = ["--lockstep", "--lockstep-timeout", repr(args.lockstep_timeout), *batch] if args.lockstep else \
        ["--speed", repr(args.speed), "--rt-priority", str(prio["plant"]), "--nice", str(nice["plant"]), *slice_arg,
         *pins["plant"]]
    kids.append(Child("plant", [*py, "plant", "--scenario", scenario_path, "--bus", bus, *common, *plant_mode,
                                *wait, *zen["plant"]], logs / "plant.log"))
    return kids


def warm_compiled_code(sc: Scenario) -> None:
    """Compile (or load) the numba kernels once here, so the children load them from the cache instead of
    each compiling them at once (seconds, on a fresh checkout) while the others wait for them."""
    import numpy as np

    from firmware_py import core
    from firmware_py.observers import Neighbours, RefInput
    from sim_plant.params import truths_for
    from sim_plant.plant import Plant

    car = truths_for(sc)[0]
    cfg = core.make_config(sc, sc.robots[0].car, sc.robot_ids[:1])
    z = np.zeros(1)
    nb = Neighbours(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)))
    core.step(cfg, core.init_state(z), core.CoreInputs(z, z, z, z + 9.81, np.zeros((1, 2), np.int64),
                                                       np.ones(1, bool), nb, RefInput(z, z, z), np.zeros(1, bool),
                                                       np.zeros(1, bool), np.ones(1, bool), np.zeros(1, bool)),
              1.0 / sc.rates.control_hz)
    plant = Plant([car], z, 0, False, sc.rates.plant_hz, sc.rates.control_hz)
    plant.sample()
    plant.advance(z, z)


def preload_process_modules(no_record: bool) -> None:
    """Import what the children import, before forking them (so none of them pays for it)."""
    import importlib

    from tools.cli import COMMANDS

    names = ["firmware", "plant", "remote"] + ([] if no_record else ["record"])
    for name in names:
        importlib.import_module(COMMANDS[name][0])
    for mod in ("comms.link", "comms.pubthread", "hal.car_io", "tools.mcaplog"):
        importlib.import_module(mod)


def restart_policy(args: argparse.Namespace) -> RestartPolicy:
    """The ``--restart``, ``--restart-backoff`` and ``--start-limit`` options as a policy.

    Raises
    ------
    ConfigError
        On a malformed ``--start-limit`` or a negative back-off.
    """
    n, _, s = str(args.start_limit).partition("/")
    try:
        burst, interval = int(n), float(s)
    except ValueError:
        burst, interval = -1, -1.0
    if burst < 0 or not interval > 0:
        raise ConfigError("command line", "--start-limit", "N/S: at most N restarts within S seconds, e.g. 3/30",
                          args.start_limit)
    if not 0 <= args.restart_backoff <= 60:
        raise ConfigError("command line", "--restart-backoff", "a delay of 0 to 60 s", args.restart_backoff)
    return RestartPolicy(args.restart, args.restart_backoff, burst, interval)


def renew_child(out: pathlib.Path) -> Callable[[Child, int], None]:
    """How a child is prepared for its n-th restart: a log of its own, and the recorder a new part file."""
    from tools.runparts import part_path

    def renew(c: Child, n: int) -> None:
        base = c.log_path.name.split(".")[0]
        c.log_path = c.log_path.with_name(f"{base}.restart{n}.log")
        if c.name == "recorder":
            i = c.argv.index("--out") + 1
            c.argv = [*c.argv[:i], str(part_path(out, n + 1)), *c.argv[i + 1:]]
    return renew


def not_restarted(kids: list[Child], lockstep: bool) -> dict[str, str]:
    """The children the policy never restarts, and why."""
    why = {"remote": "a restarted remote would replay its reference script from t = 0 (the cars keep the "
                     "last reference they received)"}
    if lockstep:
        for c in kids:
            if c.name.startswith("firmware-"):
                why[c.name] = ("lockstep: a restarted firmware starts from its initial state, not the one it died "
                               "in, so the run cannot go on deterministically; the plant's lockstep timeout ends it")
    return why


def run_faults(sc: Scenario, args: argparse.Namespace) -> tuple[Fault, ...]:
    """The scenario's ``faults:`` and the ``--fault`` options, validated, in time order."""
    names = [n for n in targets_of(sc.robot_ids) if not (n == "recorder" and args.no_record)]
    for f in sc.faults:
        if f.target not in names:
            raise ConfigError(sc.source, "faults", "no fault of the recorder with --no-record", f.describe())
    both = sc.faults + parse_fault_args(args.fault, names)
    for f in both:
        if f.t_s >= sc.duration_s:
            print(f"dualbeacon sitl: warning: fault {f.describe()} is at or past the run's end "
                  f"({sc.duration_s:g} s): it will not happen", file=sys.stderr)
    return tuple(sorted(both, key=lambda f: f.t_s))


#: exit codes: a claim did not hold; a child died or ended with an error without a fault asking for it
EXIT_CLAIMS, EXIT_CHILD = 1, 3


def watch_run(sup: Supervisor, sc: Scenario, interrupted: list[int]) -> tuple[str, dict[str, int | None]]:
    """Supervise until the plant ends (or a signal, or a start-up failure); stop the others.

    Returns
    -------
    (str, dict)
        How it ended (``done``, ``died``, ``interrupted``) and the exit codes of the children still
        running at the end.

    Raises
    ------
    ChildProcessFailed
        When a child died before the plant's first step.
    """
    everyone = [c.name for c in reversed(sup.children)]
    while True:
        if interrupted[0]:
            print(f"dualbeacon sitl: {signal.Signals(interrupted[0]).name}: stopping every process",
                  file=sys.stderr, flush=True)
            return "interrupted", sup.stop_all(everyone, STOP_GRACE_S)
        end = sup.poll()
        if end == "start-failed":
            bad = sup.failed_at_start
            sup.stop_all(everyone, STOP_GRACE_S)
            raise ChildProcessFailed(f"{bad.name} {how_it_ended(bad.proc.returncode)} before the plant's first "
                                     f"step; the run failed. End of {bad.log_path}:\n{bad.tail()}")
        if end is not None:
            break
        time.sleep(POLL_S)
    order = [c.name for c in sup.children if c.name.startswith("firmware")] + ["remote", "recorder", "plant"]
    codes = sup.stop_all([n for n in order if n in sup.by], STOP_GRACE_S)
    if end == "died":
        plant = sup.by["plant"]
        asked = "plant" not in sup.unasked_failures()
        sup.event("end", "plant", f"the run ended early, at t = {sup.now_s() or 0.0:.2f} s of {sc.duration_s:g} s "
                  f"(plant: {how_it_ended(plant.proc.returncode)})", "WARNING" if asked else "ERROR", asked=asked)
        if plant.proc.returncode != -signal.SIGKILL:
            print(f"dualbeacon sitl: end of {plant.log_path}:\n{plant.tail()}", file=sys.stderr)
    return end, codes


def finish_run(sup: Supervisor, sc: Scenario, args: argparse.Namespace, out: pathlib.Path, wall: float,
               codes: dict[str, int | None]) -> int:
    """The log made whole, summary.json and figures, and the exit code (see the module's docstring)."""
    for line in faulted_cars(out / "logs"):
        print(f"dualbeacon sitl: {line}", file=sys.stderr)
    failures = [f"{n} {how_it_ended(c)} at shutdown" for n, c in codes.items()
                if c not in (0, None, -signal.SIGTERM, -signal.SIGINT) and not sup.lockstep_consequence(c)]
    failures += [f"{n} died without a fault asking for it" for n in sup.unasked_failures()]
    claims_ok = True
    if not args.no_record:
        from tools.cmd_sim import summarise_log
        from tools.runparts import finish_log, part_path

        n_parts = 1 + len(sup.watch["recorder"].restarts)
        for line in finish_log(out, [part_path(out, i) for i in range(1, n_parts + 1)], sup.events,
                               sup.clock.first_wall_s if sup.clock else None):
            print(f"dualbeacon sitl: {line}", file=sys.stderr)
        summary = summarise_log(out, wall, figures=not args.no_figures)
        if not summary.get("all_claims_hold", True):
            full = args.duration is None or args.duration >= load_scenario(args.scenario).duration_s
            judged = "" if full else (f" (not judged for the exit code: --duration {args.duration:g} s is shorter "
                                      "than the scenario's, and the formation claims need the full run)")
            failed = [c["key"] for c in summary.get("claims", []) if c.get("ok") is False]
            print(f"dualbeacon sitl: claims that do not hold: {', '.join(failed)} (summary.json; `dualbeacon "
                  f"report {out}`){judged}", file=sys.stderr)
            claims_ok = not full
    if failures:
        print(f"dualbeacon sitl: the run failed: {'; '.join(failures)}; see {out / 'logs'}", file=sys.stderr)
        return EXIT_CHILD
    return 0 if claims_ok else EXIT_CLAIMS


def check_firmware_python(python: str, spawn: str) -> None:
    """``--firmware-python``: an interpreter that runs ``-m firmware_py``, and children that are exec'd.

    Raises
    ------
    ConfigError
        When the interpreter is missing, cannot import the firmware, or ``--spawn fork`` was asked for.
    """
    if spawn == "fork":
        raise ConfigError("command line", "--firmware-python", "--spawn exec (a forked child is this interpreter)",
                          "--spawn fork")
    try:
        r = subprocess.run([python, "-P", "-m", "firmware_py", "--help"], capture_output=True, text=True, timeout=120,
                           cwd="/")
    except OSError as exc:
        raise ConfigError("command line", "--firmware-python", "a Python interpreter", f"{python}: {exc.strerror}") \
            from None
    if r.returncode:
        raise ConfigError("command line", "--firmware-python", "an interpreter with firmware_py installed "
                          "(pip install '.[car]')", (r.stderr.strip().splitlines() or [python])[-1])


def main(args: argparse.Namespace) -> int:
    sc = load_scenario(args.scenario).with_overrides(args.duration, args.seed)
    truths_for(sc)  # the plant's truth: block is checked before any process starts
    if len(sc.robots) > 63:
        raise ConfigError(sc.source, "robots", "at most 63 cars for a SITL (CAN node ids 1..63 on one bus); "
                          "`dualbeacon sim` runs up to 1000", f"{len(sc.robots)} cars")
    faults = run_faults(sc, args)
    policy = restart_policy(args)
    if args.firmware_python:
        check_firmware_python(args.firmware_python, args.spawn)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    iface, chan = resolve_bus(args.bus)   # may re-run this command in a user namespace: before the warm-up
    warm_compiled_code(sc)
    if (notice := scheduling_notice(args)) is not None:
        print(f"dualbeacon sitl: {notice}", file=sys.stderr, flush=True)
    kids = build_children(sc, args.scenario, out, args, iface, chan)
    sup = Supervisor(kids, policy, faults, not_restarted(kids, args.lockstep), renew_child(out),
                     end_s=sc.duration_s, lockstep=args.lockstep)
    interrupted = [0]

    def on_signal(signum: int, _frame: object) -> None:
        interrupted[0] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.monotonic()
    if args.spawn == "fork":
        preload_process_modules(args.no_record)
    try:
        sup.start(env, fork=args.spawn == "fork")
        from hal.bus import CanConfig

        sup.clock = PlantClock(CanConfig(interface=iface, channel=chan), sc.robots[0].node_id, sc.rates.control_hz)
        print(f"dualbeacon sitl: {sc.name}: {len(sc.robots)} car(s), "
              f"{'lockstep' if args.lockstep else f'real time x{args.speed:g}'}, bus {iface}:{chan}, logs in "
              f"{out / 'logs'}" + (f"; faults: {'; '.join(f.describe() for f in faults)}" if faults else ""),
              file=sys.stderr, flush=True)
        end, codes = watch_run(sup, sc, interrupted)
    finally:
        sup.stop_all([c.name for c in reversed(kids)], STOP_GRACE_S)   # none left running, whatever happened
        for s, h in old.items():
            signal.signal(s, h)
        if sup.clock is not None:
            sup.clock.close()
    if end == "interrupted":
        if not args.no_record:       # the recorders finished their parts on SIGINT; the journal joins them
            from tools.runparts import finish_log, part_path

            finish_log(out, [part_path(out, i) for i in range(1, 2 + len(sup.watch["recorder"].restarts))],
                       sup.events, sup.clock.first_wall_s if sup.clock else None)
        return 130
    wall = time.monotonic() - t0
    ran_s = sc.duration_s if end != "died" else (sup.now_s() or 0.0)
    print(f"dualbeacon sitl: done in {wall:.1f} s ({ran_s / wall:.2f}x real time)", file=sys.stderr)
    return finish_run(sup, sc, args, out, wall, codes)
