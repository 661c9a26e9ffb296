"""A MAVLink autopilot simulator for the tests: ArduCopter GUIDED or PX4 OFFBOARD over UDP loopback (127.0.0.1),
a TCP server (as ArduPilot SITL and mavlink-router offer) or a serial line (the master side of a pseudo-terminal).

It speaks pymavlink the way the real autopilots do, with the vehicle's answer from the fitted
:class:`eval.autopilot_model.AutopilotModel`:

- heartbeat at 1 Hz from system 1 component 1 (ArduCopter: autopilot 3, GUIDED = custom_mode 4; PX4: autopilot 12,
  custom_mode main mode in bits 16-23, sub mode in bits 24-31), armed = base_mode bit 7;
- ArduCopter streams telemetry only after MAV_CMD_SET_MESSAGE_INTERVAL; PX4 streams its default set at once;
- SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with type_mask 1479 or 3527 is followed in GUIDED/OFFBOARD
  and ignored otherwise; ArduCopter holds the last velocity 3 s and then stops; PX4 refuses OFFBOARD without a prior
  setpoint stream (> 1 s at >= 2 Hz) and falls back to AUTO.LOITER after 1 s without setpoints;
- MAV_CMD_DO_SET_MODE is answered with COMMAND_ACK (accepted / denied);
- with a signing key, unsigned or badly signed messages are dropped (counted in ``rejected_unsigned``);
- messages addressed to another system id are ignored;
- :meth:`AutopilotSim.reboot` forgets every SET_MESSAGE_INTERVAL and restarts the boot clock (``time_boot_ms``), as
  a real reboot does; it may be silent meanwhile (``down_s``).

It deliberately encodes modes with pymavlink's own tables (``mode_mapping_acm``, ``px4_map``), not with the
project's ``hw.mavlink``, so that the two sides do not share a bug. Runs in a background thread, stops by itself
after ``max_runtime_s``.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect("ardupilotmega")

from eval.autopilot_model import AutopilotModel, VelocitySetpoint  # noqa: E402

mavlink = mavutil.mavlink
_ACM_NUMBER = {name: num for num, name in mavutil.mode_mapping_acm.items()}
# project mode names for PX4 -> pymavlink's px4_map names
_PX4_NAME = {"OFFBOARD": "OFFBOARD", "POSCTL": "POSCTL", "AUTO.LOITER": "LOITER", "ALTCTL": "ALTCTL",
             "AUTO.LAND": "LAND", "AUTO.RTL": "RTL", "MANUAL": "MANUAL"}
_PX4_FROM_MAIN_SUB = {}
for _ours, _theirs in _PX4_NAME.items():
    _b, _main, _sub = mavutil.px4_map[_theirs]
    _PX4_FROM_MAIN_SUB[(_main, _sub)] = _ours


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _PtyMaster(mavutil.mavfile):
    """pymavlink on the master side of a pseudo-terminal: the autopilot's end of a serial line whose other end
    (``os.ttyname`` of the slave) the companion opens as a serial device."""

    def __init__(self, fd: int, **kwargs) -> None:
        os.set_blocking(fd, False)
        super().__init__(fd, f"pty:{fd}", **kwargs)

    def recv(self, n=None) -> bytes:
        try:
            return os.read(self.fd, n or 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, buf) -> int:
        return os.write(self.fd, bytes(buf))

    def close(self) -> None:
        pass  # the descriptor belongs to whoever opened the pty


@dataclass(frozen=True)
class ReceivedSetpoint:
    t_s: float  # sim time of arrival
    mode: str  # the mode it arrived in
    velocity_enu_mps: tuple[float, float, float]
    yaw_rate_enu_radps: float
    src: tuple[int, int]


class AutopilotSim:
    """A simulated autopilot sending to ``127.0.0.1:companion_port`` (the companion listens with udpin).

    kind: "arducopter" or "px4". start_mode: the mode at start (ArduCopter default LOITER, PX4 POSCTL). yaw_rad:
    the vehicle's heading in the autopilot's local ENU frame at start (its ATTITUDE yaw).
    url: another pymavlink connection for the autopilot's side (e.g. ``tcpin:127.0.0.1:PORT``, a TCP server the
    companion connects to with ``tcp:``); pty_fd: the master descriptor of a pty whose slave the companion opens
    as a serial line. By default it sends UDP to ``companion_port``.
    """

    def __init__(
        self,
        kind: str,
        companion_port: int,
        *,
        sysid: int = 1,
        compid: int = 1,
        start_mode: str | None = None,
        armed: bool = True,
        signing_key: bytes | None = None,
        max_runtime_s: float = 600.0,
        vehicle_type: int = mavlink.MAV_TYPE_HEXAROTOR,
        url: str | None = None,
        pty_fd: int | None = None,
        yaw_rad: float = 0.0,
    ) -> None:
        self.kind = kind
        self.sysid, self.compid = sysid, compid
        self.model = AutopilotModel(kind, mode=start_mode or ("LOITER" if kind == "arducopter" else "POSCTL"),
                                    armed=armed, yaw_rad=yaw_rad)
        if pty_fd is not None:
            self.conn = _PtyMaster(pty_fd, source_system=sysid, source_component=compid)
        else:
            self.conn = mavutil.mavlink_connection(
                url or f"udpout:127.0.0.1:{companion_port}", source_system=sysid, source_component=compid
            )
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.rejected_unsigned = 0
        if signing_key is not None:

            def _refuse(_mav, _msg_id) -> bool:
                self.rejected_unsigned += 1
                return False

            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=_refuse, link_id=0)
        self.vehicle_type = vehicle_type
        self.max_runtime_s = max_runtime_s
        self.landed_state = mavlink.MAV_LANDED_STATE_IN_AIR  # what EXTENDED_SYS_STATE reports (set_landed)
        self.odometry: list[tuple[float, dict]] = []  # ODOMETRY received (external navigation)
        self.odometry_refused = 0
        self.intervals_s: dict[int, float] = self._default_intervals()
        self._next_send: dict[int, float] = {}
        self._boot_s = 0.0  # sim time of the last boot: time_boot_ms counts from it
        self._down_until_s = 0.0  # rebooting: nothing sent, nothing received before this sim time
        self.setpoints: list[ReceivedSetpoint] = []
        self.commands: list[tuple[float, int, tuple, int]] = []  # (t, command, params, result)
        self.heartbeats_from_companion: list[tuple[float, int, int, int]] = []  # (t, sys, comp, type)
        self.ignored_other_target = 0
        self.send_enabled = True  # False simulates a dead link (no heartbeat, no telemetry)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"autopilot-sim-{kind}", daemon=True)

    # ------------------------------------------------------------------ control
    def start(self) -> AutopilotSim:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.conn.close()

    def __enter__(self) -> AutopilotSim:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def _default_intervals(self) -> dict[int, float]:
        """What streams at boot, before any SET_MESSAGE_INTERVAL: nothing on ArduCopter (to a new link), PX4's
        onboard link its default set."""
        if self.kind != "px4":
            return {}
        return {mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 20.0, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 20.0}

    def reboot(self, down_s: float = 0.0) -> float:
        """Reboot the autopilot's MAVLink side: every message interval asked for is forgotten and ``time_boot_ms``
        restarts from 0 when it is back, ``down_s`` later (silent meanwhile: no heartbeat, commands lost). Mode,
        armed state and the vehicle's motion are kept (the reboot is the link's, not the flight's). Returns the sim
        time of the reboot."""
        with self._lock:
            now = self.now()
            self.intervals_s = self._default_intervals()
            self._next_send = {}
            self._boot_s = self._down_until_s = now + float(down_s)
            return now

    def pilot_set_mode(self, mode: str) -> None:
        """A pilot's RC mode switch (not over this link)."""
        with self._lock:
            self.model.step(0.0, None, max(self.now(), self.model.t_s))
            self.model.request_mode(mode, self.model.t_s)

    @property
    def mode(self) -> str:
        with self._lock:
            return self.model.mode

    def state(self):
        with self._lock:
            return self.model.state()

    def setpoints_after(self, t_s: float) -> list[ReceivedSetpoint]:
        with self._lock:
            return [s for s in self.setpoints if s.t_s > t_s]

    # -------------------------------------------------------------------- loop
    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set() and self.now() < self.max_runtime_s:
            now = self.now()
            self._receive(now)
            with self._lock:
                self.model.step(0.0, None, max(now, self.model.t_s))
                st = self.model.state()
                # (under the lock: a reboot from another thread comes between two sends, not inside one)
                up, boot_s, intervals = now >= self._down_until_s, self._boot_s, list(self.intervals_s.items())
            if self.send_enabled and up:
                if now >= next_hb:
                    self._send_heartbeat(st)
                    # 1 Hz unless the companion asked for HEARTBEAT (id 0) faster with SET_MESSAGE_INTERVAL
                    next_hb = now + min(1.0, self.intervals_s.get(mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1.0))
                for mid, period in intervals:
                    if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                        continue
                    if now >= self._next_send.get(mid, 0.0):
                        self._send_stream(mid, st, now, boot_s)
                        self._next_send[mid] = now + period
            time.sleep(0.002)

    def _receive(self, now: float) -> None:
        for _ in range(200):
            try:
                msg = self.conn.recv_msg()
            except OSError:
                return  # nobody listening yet (ICMP port unreachable on loopback)
            if msg is None:
                return
            if now < self._down_until_s:
                continue  # rebooting: nobody is listening
            self._handle(msg, now)

    def _for_me(self, msg) -> bool:
        if msg.target_system not in (0, self.sysid):
            self.ignored_other_target += 1
            return False
        return True

    def _handle(self, msg, now: float) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            self.heartbeats_from_companion.append((now, msg.get_srcSystem(), msg.get_srcComponent(), msg.type))
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_me(msg):
                return
            if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or msg.type_mask not in (1479, 3527):
                return
            yr = -msg.yaw_rate if msg.type_mask == 1479 else 0.0
            sp = VelocitySetpoint(np.array([msg.vy, msg.vx, -msg.vz]), yr)
            with self._lock:
                self.model.step(0.0, None, max(now, self.model.t_s))
                self.setpoints.append(ReceivedSetpoint(now, self.model.mode, (msg.vy, msg.vx, -msg.vz), yr,
                                                       (msg.get_srcSystem(), msg.get_srcComponent())))
                self.model.receive(sp, self.model.t_s)
        elif t == "ODOMETRY":
            # external navigation: ArduPilot takes only pose in LOCAL_FRD with velocity in BODY_FRD
            if msg.frame_id != mavlink.MAV_FRAME_LOCAL_FRD or msg.child_frame_id != mavlink.MAV_FRAME_BODY_FRD:
                self.odometry_refused += 1
                return
            self.odometry.append((now, {k: getattr(msg, k) for k in (
                "time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed", "pose_covariance",
                "velocity_covariance", "reset_counter", "estimator_type", "quality")}))
        elif t == "COMMAND_LONG":
            if not self._for_me(msg):
                return
            result = self._command(msg, now)
            self.commands.append((now, msg.command, (msg.param1, msg.param2, msg.param3), result))
            self.conn.mav.command_ack_send(msg.command, result)

    def _command(self, msg, now: float) -> int:
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = int(msg.param1), msg.param2
            if us < 0:
                self.intervals_s.pop(mid, None)
            else:
                self.intervals_s[mid] = max(us, 1000.0) * 1e-6
            return mavlink.MAV_RESULT_ACCEPTED
        if msg.command == mavlink.MAV_CMD_DO_SET_MODE:
            if self.kind == "arducopter":
                name = mavutil.mode_mapping_acm.get(int(msg.param2))
            else:
                main, sub = int(msg.param2), int(msg.param3)
                name = _PX4_FROM_MAIN_SUB.get((main, sub if main == 4 else 0))
            if name is None:
                return mavlink.MAV_RESULT_DENIED
            with self._lock:
                self.model.step(0.0, None, max(now, self.model.t_s))
                ok = self.model.request_mode(name, self.model.t_s)
            return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
        if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            with self._lock:
                self.model.armed = msg.param1 == 1.0
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    # ---------------------------------------------------------------- telemetry
    def _send_heartbeat(self, st) -> None:
        armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if st.armed else 0
        if self.kind == "arducopter":
            base = 89 | armed  # as the SITL recording: custom mode enabled + stabilize + guided flags
            custom = _ACM_NUMBER[st.mode]
            autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        else:
            b, main, sub = mavutil.px4_map[_PX4_NAME[st.mode]]
            base = b | armed
            custom = (main << 16) | (sub << 24)
            autopilot = mavlink.MAV_AUTOPILOT_PX4
        self.conn.mav.heartbeat_send(self.vehicle_type, autopilot, base, custom, mavlink.MAV_STATE_ACTIVE)

    def _send_stream(self, mid: int, st, now: float, boot_s: float) -> None:
        tb = int((now - boot_s) * 1000)
        p, v = st.position_enu_m, st.velocity_enu_mps
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self.conn.mav.local_position_ned_send(tb, p[1], p[0], -p[2], v[1], v[0], -v[2])
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            yaw_ned = (math.pi / 2 - st.yaw_rad + math.pi) % (2 * math.pi) - math.pi
            self.conn.mav.attitude_send(tb, 0.0, 0.0, yaw_ned, 0.0, 0.0, -st.yaw_rate_radps)
        elif mid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat0, lon0 = 34.6147, -112.4513
            lat = lat0 + p[1] / 111_320.0
            lon = lon0 + p[0] / (111_320.0 * math.cos(math.radians(lat0)))
            self.conn.mav.global_position_int_send(
                tb, int(lat * 1e7), int(lon * 1e7), int((1580 + p[2]) * 1000), int(p[2] * 1000),
                int(v[1] * 100), int(v[0] * 100), int(-v[2] * 100), 65535,
            )
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            self.conn.mav.sys_status_send(0, 0, 0, 500, 16000, -1, -1, 0, 0, 0, 0, 0, 0)
        elif mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.conn.mav.extended_sys_state_send(0, self.landed_state)
        elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            pass  # the 1 Hz heartbeat runs anyway


def _sim_proc(kind: str, port: int, kwargs: dict, conn) -> None:
    """Child process body of :class:`SimProcess`: run the simulator and answer the parent's requests."""
    sim = AutopilotSim(kind, port, **kwargs).start()
    try:
        while sim._thread.is_alive():
            if not conn.poll(0.02):
                continue
            cmd, arg = conn.recv()
            if cmd == "pilot_mode":
                sim.pilot_set_mode(arg)
                conn.send(("ok", sim.now() + sim._t0))
            elif cmd == "link":
                sim.send_enabled = bool(arg)
                conn.send(("ok", sim.now() + sim._t0))
            elif cmd == "landed":
                sim.landed_state = int(arg)
                conn.send(("ok", sim.now() + sim._t0))
            elif cmd == "reboot":
                conn.send(("ok", sim.reboot(arg) + sim._t0))
            elif cmd == "query":
                with sim._lock:
                    st = sim.model.state()
                    conn.send(("state", {
                        "t0_monotonic": sim._t0, "now": sim.now(), "mode": st.mode, "armed": st.armed,
                        "velocity_enu_mps": st.velocity_enu_mps.tolist(), "following": st.following,
                        "setpoints": [(s.t_s, s.mode) for s in sim.setpoints],
                        "commands": [(t, c, r) for t, c, _p, r in sim.commands],
                        "rejected_unsigned": sim.rejected_unsigned, "events": list(sim.model.events),
                        "odometry": list(sim.odometry), "odometry_refused": sim.odometry_refused,
                    }))
            elif cmd == "stop":
                break
    finally:
        sim.stop()


class SimProcess:
    """An :class:`AutopilotSim` in its own process (so that it does not share Python's lock with the live loop).

    Times it reports are its own (seconds since its start); ``t0_monotonic`` converts them to time.monotonic().
    """

    def __init__(self, kind: str, companion_port: int, **kwargs) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_sim_proc, args=(kind, companion_port, kwargs, child), daemon=True,
                                name=f"autopilot-sim-{kind}")

    def start(self) -> SimProcess:
        self.proc.start()
        return self

    def _ask(self, cmd: str, arg=None, timeout_s: float = 10.0):
        self._conn.send((cmd, arg))
        if not self._conn.poll(timeout_s):
            raise TimeoutError(f"autopilot simulator did not answer {cmd!r}")
        return self._conn.recv()[1]

    def pilot_set_mode(self, mode: str) -> float:
        """Switch mode as a pilot would; returns the time.monotonic() of the switch."""
        return self._ask("pilot_mode", mode)

    def set_link(self, enabled: bool) -> float:
        """Stop (False) or resume everything the autopilot sends; returns time.monotonic()."""
        return self._ask("link", enabled)

    def set_landed(self, state: int) -> float:
        """The MAV_LANDED_STATE EXTENDED_SYS_STATE reports from now on; returns time.monotonic()."""
        return self._ask("landed", state)

    def reboot(self, down_s: float = 0.0) -> float:
        """Reboot the autopilot (:meth:`AutopilotSim.reboot`); returns the time.monotonic() of the reboot."""
        return self._ask("reboot", down_s)

    def query(self) -> dict:
        return self._ask("query")

    def stop(self) -> None:
        try:
            self._conn.send(("stop", None))
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.terminate()  # our own child, by handle
            self.proc.join(timeout=1.0)

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
