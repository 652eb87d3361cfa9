"""Driving the firmware shell on a log: one car (:func:`resim_robot`) or every car (:func:`resim_log`)."""
from __future__ import annotations

from base.errors import LockstepTimeout, LogError
from hal import codec
from tools.resim.compare import compare_commands
from tools.resim.log import ResimLog, detect_lockstep, logged_commands, read_log
from tools.resim.report import ResimReport, RobotResult
from tools.resim.standins import LogCarIO, LogLink
from tools.resim.tags import check_tags, keys_dir_of


def resim_robot(log: ResimLog, robot_id: str, lockstep: bool, timeout_s: float = 1.0) -> RobotResult:
    """Run one car's firmware shell on its logged sensor frames and compare its commands.

    Parameters
    ----------
    log : ResimLog
    robot_id : str
        A robot of the log's scenario.
    lockstep : bool
        Whether the log is from a lockstep run (exact comparison) or not (statistics).
    timeout_s : float, optional
        Bound passed to the shell, s (the log-backed link never waits).

    Returns
    -------
    RobotResult

    Raises
    ------
    LogError
        The robot is not in the scenario, or the log has no sensor frames of its node.
    """
    from firmware_py.loops import run_lockstep, start_up
    from firmware_py.shell import CarShell

    sc = log.scenario
    robot = next((r for r in sc.robots if r.id == robot_id), None)
    if robot is None:
        raise LogError(f"{log.path}: robot {robot_id!r} is not in the logged scenario {sc.name!r} "
                       f"(robots: {', '.join(sc.robot_ids)})")
    node = robot.node_id
    sensor_cmds = {codec.message_info(codec.IMU).command, codec.message_info(codec.ENCODERS).command}
    if not any(lf.frame.arbitration_id >> codec.NODE_SHIFT == node
               and lf.frame.arbitration_id & codec.COMMAND_MASK in sensor_cmds for lf in log.frames):
        raise LogError(f"{log.path}: no IMU/encoder frames of car {robot_id} (node {node}) in the log")
    io = LogCarIO(log.frames, node)
    link = LogLink(robot_id, sc.topology.hears(sc.robot_ids)[robot_id], sc.robot_ids, log.beacons, log.references)
    shell = CarShell(sc, robot_id, io, link, lockstep=True, lockstep_timeout_s=timeout_s)
    shell.arm_request = True                         # the SITL launcher starts every firmware with --arm
    steps = int(round(sc.duration_s * sc.rates.control_hz))
    stop = [False]
    stopped = None
    try:
        first = start_up(shell, link, timeout_s, set(), stop)
        run_lockstep(shell, steps, timeout_s, stop, first)
    except LockstepTimeout as exc:
        stopped = f"re-simulation stopped at step {shell.k}: {exc} (not in the log)"
    finally:
        shell.stop_motors()                          # as `dualbeacon firmware` does on exit
    logged = logged_commands(log, node)
    got = io.commands
    cmp = compare_commands(logged, got, shell.dt, lockstep)
    return RobotResult(robot_id, node, len(logged), len(got), cmp["compared"], cmp["identical_bytes"],
                       cmp["identical_values"], cmp["first_mismatch"], cmp["max_abs_dtorque_nm"],
                       cmp["mean_abs_dtorque_nm"], cmp["enable_differs"], cmp["logged_enabled"], shell.k, stopped,
                       {k: v for k, v in io.rejected.items() if v}, len(link.published_beacons),
                       link.missing_beacons)


def resim_log(path: str, robot: str | None = None, keys_dir: str | None = None) -> ResimReport:
    """Re-simulate every car of a log (or one), compare its motor commands, and verify the logged tags.

    Parameters
    ----------
    path : str
        The MCAP file.
    robot : str or None
        Only this car.
    keys_dir : str or None
        The run's key directory (default: as :func:`tools.resim.tags.keys_dir_of` finds it).

    Raises
    ------
    LogError
        See :func:`read_log` and :func:`resim_robot`.
    ConfigError
        A bad key directory.
    """
    log = read_log(path)
    ids = log.scenario.robot_ids
    if robot is not None and robot not in ids:
        raise LogError(f"{path}: robot {robot!r} is not in the logged scenario {log.scenario.name!r} "
                       f"(robots: {', '.join(ids)})")
    lockstep, basis = detect_lockstep(log)
    results = [resim_robot(log, r, lockstep) for r in ([robot] if robot else ids)]
    tags = check_tags(path, keys_dir_of(path, keys_dir))
    return ResimReport(path, log.scenario.name, lockstep, basis, results, log.recorder_can_gaps, tags)
