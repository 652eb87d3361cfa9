"""The firmware's side of the remote's fleet commands: pre-arm checks, acks, the dead-man.

Each cycle the shell asks :meth:`CommandHandler.events` for this cycle's (arm, stop, kill). The
commands come from the link, verified (the remote's Ed25519 signature) and checked there: in real time
those received since the last cycle, in lockstep those stamped for this step (sender time within half a
period of it, as ``sim`` applies them at round(t_s * control_hz)). An ARM passes the pre-arm checks
(:mod:`firmware_py.prearm`) or is refused with the failed check's name: in the ack to the remote, in
telemetry (``arm_refused_code``) and on stderr (journald on a car). In real time, a car that hears
nothing from the remote for ``limits.remote_timeout_s`` (its commands, heartbeats or reference) makes a
controlled STOP (HOLD), once per silence.
"""
from __future__ import annotations

import sys
from typing import Any, Iterable

from comms.messages import Command, CommandAck, CommandKind
from firmware_py.prearm import REASONS, ArmState, calibrated, refusal
from base.config import Scenario


class CommandHandler:
    """One car's command state.

    Parameters
    ----------
    sc : Scenario
    robot_id : str
    hears : iterable of str
        The neighbours it hears (all must be present to arm).
    lockstep : bool
    """

    def __init__(self, sc: Scenario, robot_id: str, hears: Iterable[str], lockstep: bool) -> None:
        self.robot_id, self.lockstep, self.limits = robot_id, lockstep, sc.limits
        self.hears = tuple(hears)
        self.calibrated = calibrated(sc.car_of(robot_id))
        self.dt = 1.0 / sc.rates.control_hz
        self.present: set[str] = set()
        self.ack_seq = 0
        self.refused_code = 0          # 1 + index into prearm.REASONS of the last refused ARM, 0 none
        self.accepted = self.refused = self.deadman_stops = 0
        self.deadman_tripped = False
        self.started_s: float | None = None

    def heard(self, beacons: Any) -> None:
        """Note the neighbours whose beacon this cycle read (any mode: present, if not steering)."""
        if beacons is not None:
            self.present = set(beacons)

    def received(self, link: Any, k: int) -> list[Command]:
        """The commands that apply at step ``k``."""
        if self.lockstep:
            stamped = getattr(link, "commands_stamped", None)
            return [] if stamped is None else stamped((k - 0.5) * self.dt, (k + 0.5) * self.dt)
        take = getattr(link, "take_commands", None)
        return [] if take is None else take()

    def events(self, link: Any, k: int, arm_state: ArmState, driving: bool,
               motors_on: bool = False) -> tuple[bool, bool, bool]:
        """This cycle's (arm, stop, kill) from the remote and the dead-man; acks sent, refusals logged.

        Parameters
        ----------
        link : comms.link.BeaconLink or None
        k : int
            The step about to be taken.
        arm_state : ArmState
            The car as the pre-arm checks see it now (its ``missing`` is filled here).
        driving : bool
            The car is BALANCING (the dead-man stops only a balancing car).
        motors_on : bool
            BALANCING or HOLD: an ARM then needs no pre-arm check (it resumes a held car).
        """
        arm = stop = kill = False
        if link is None:
            return arm, stop, kill
        st = ArmState(arm_state.pitch_rad, arm_state.pitch_rate_rad_s, arm_state.v_m_s, self.calibrated,
                      arm_state.sensor_age_s, [j for j in self.hears if j not in self.present], arm_state.fault)
        for c in self.received(link, k):
            why = None
            if c.command == CommandKind.ARM:
                # the checks guard turning the motors on; a car that drives (BALANCING, HOLD) resumes
                why = None if motors_on else refusal(self.limits, st)
                arm = arm or why is None
            elif c.command == CommandKind.STOP:
                stop = True
            elif c.command == CommandKind.KILL:
                kill = True
            self.answer(link, k, c, why)
        if not self.lockstep:
            stop = self.deadman(link, driving) or stop
        return arm, stop, kill

    def answer(self, link: Any, k: int, c: Command, why: str | None) -> None:
        if why is None:
            self.accepted += 1
        else:
            self.refused += 1
            self.refused_code = 1 + REASONS.index(why)
            print(f"firmware {self.robot_id}: ARM refused at step {k}: {why}", file=sys.stderr, flush=True)
        publish = getattr(link, "publish_ack", None)
        if publish is not None:
            publish(CommandAck(k * self.dt, self.ack_seq, c.seq, self.robot_id, c.command, why is None, why or "ok"))
            self.ack_seq += 1

    def deadman(self, link: Any, driving: bool) -> bool:
        """True once a silence of the remote passes ``limits.remote_timeout_s`` (0: no dead-man)."""
        timeout = self.limits.remote_timeout_s
        heard = getattr(link, "remote_heard_s", None)
        if timeout <= 0 or heard is None:
            return False
        now = link.now()
        if self.started_s is None:
            self.started_s = now
        last = heard()
        silent = now - (last if last is not None else self.started_s)
        if silent <= timeout:
            self.deadman_tripped = False
            return False
        if self.deadman_tripped or not driving:
            return False
        self.deadman_tripped = True
        self.deadman_stops += 1
        print(f"firmware {self.robot_id}: the remote is silent for {silent:.2f} s (> limits.remote_timeout_s "
              f"= {timeout:g} s): controlled stop", file=sys.stderr, flush=True)
        return True

    def fields(self) -> dict[str, float]:
        """Telemetry: ``arm_refused_code`` (1 + index into prearm.REASONS, 0 none) and the counts."""
        return {"arm_refused_code": float(self.refused_code), "commands_accepted": float(self.accepted),
                "arm_refused": float(self.refused), "deadman_stops": float(self.deadman_stops)}
